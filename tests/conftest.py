"""Suite-wide settings: one torch thread, LIBERO config in a temp folder, Prefect analytics off, one Prefect test server."""

import os
import tempfile

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
# One Prefect server serves the whole session, so its tables grow past the API's default page of
# 200 rows; tests read everything and filter their own runs.
os.environ.setdefault("PREFECT_SERVER_API_DEFAULT_LIMIT", "100000")
os.environ.setdefault("LIBERO_CONFIG_PATH", tempfile.mkdtemp(prefix="libero-config-"))

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def prefect_harness():
    """One real temporary Prefect server and database for the whole session (prefect's own test
    harness); yields its API URL. One only: nested harnesses send runs to one server while the
    client reads another. Tests filter the records of their own runs."""
    from prefect.settings import get_current_settings
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield str(get_current_settings().api.url)
