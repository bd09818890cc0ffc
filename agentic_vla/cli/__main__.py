import sys

from agentic_vla.cli import main

sys.exit(main())
