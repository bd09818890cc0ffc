import sys

from agentic_vla.envs.native import main

sys.exit(main())
