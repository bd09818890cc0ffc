import pytest


@pytest.fixture(scope="session")
def prefect_harness():
    """A real temporary Prefect server and database for the session (prefect's own test harness)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield
