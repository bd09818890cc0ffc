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


# The fast lane, `pytest -m "not integration"`, runs the unit tests in under 3 minutes on 2 cores.
# A test is `integration` when it is marked `slow`, when it uses a fixture that starts a server
# (below), or when it lives under one of these folders or in one of these modules: they build real
# simulator environments (make_env, RolloutEngine, collect_demos, expert episodes), run Prefect
# flows (adapt_flow, sft_flow, demo_flow, curriculum), start worker processes or servers, or train
# and evaluate policies end to end. Chosen from the code (grep for those names) and checked against
# the durations of a fast-lane run: no module left in the fast lane takes seconds per test.
INTEGRATION_DIRS = (
    "tests/bench/",  # benchmark protocols end to end
    "tests/cli/",  # the CLI in subprocesses
    "tests/envs/",  # real robosuite/LIBERO environments
    "tests/experts/",  # scripted experts driving real environments
    "tests/flows/",  # Prefect flows on the session's Prefect server
    "tests/ops/",  # deployments served in subprocesses, bench scripts, the Prefect server
    "tests/rollout/",  # RolloutEngine with worker processes
)
INTEGRATION_MODULES = (
    "tests/critics/test_http_progress.py",  # make_env + RolloutEngine against a local server
    "tests/critics/test_learned_progress.py",  # expert demos, training, a spawned RolloutEngine worker
    "tests/critics/test_lge_gating.py",  # trains bases and runs adapt_flow
    "tests/critics/test_state_progress.py",  # make_env on robosuite and LIBERO scenes
    "tests/critics/test_engine_critics.py",  # RolloutEngine, one with a worker process
    "tests/critics/test_scene_critic.py",  # make_env on LIBERO
    "tests/memory_store/test_memory_concurrency.py",  # writer subprocesses
    "tests/memory_store/test_memory_crash.py",  # subprocesses killed mid-write
    "tests/policy/test_dagger.py",  # make_env + expert episodes
)
# Fixtures that start a server for the session: Prefect's test server, a PostgreSQL cluster.
SERVER_FIXTURES = ("prefect_harness", "postgres_server")


def _is_integration(item, rel: str) -> bool:
    if item.get_closest_marker("slow") is not None:
        return True
    if rel.startswith(INTEGRATION_DIRS) or rel in INTEGRATION_MODULES:
        return True
    if any(name in item.fixturenames for name in SERVER_FIXTURES):
        return True
    # The memory store's `location` fixture starts the PostgreSQL cluster on its "postgresql" leg.
    callspec = getattr(item, "callspec", None)
    return callspec is not None and callspec.params.get("location") == "postgresql"


def pytest_collection_modifyitems(config, items):
    for item in items:
        try:
            rel = item.path.relative_to(config.rootpath).as_posix()
        except ValueError:  # a test file outside the repository
            continue
        if _is_integration(item, rel):
            item.add_marker(pytest.mark.integration)
