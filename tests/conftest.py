"""Suite-wide settings: one torch thread, LIBERO config in a temp folder, Prefect analytics off."""

import os
import tempfile

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("LIBERO_CONFIG_PATH", tempfile.mkdtemp(prefix="libero-config-"))

import torch  # noqa: E402

torch.set_num_threads(1)
