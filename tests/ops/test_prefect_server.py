"""The local Prefect server the CLI starts: loopback only, healthy, stoppable."""

import os
import socket

import pytest

from ops import prefect_server


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ensure_server_starts_a_loopback_server_and_stops_it(tmp_path, monkeypatch):
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    port = _free_port()
    try:
        api_url = prefect_server.ensure_server(port=port, timeout=120)
        assert api_url == f"http://127.0.0.1:{port}/api"
        assert prefect_server.is_healthy(api_url)
        assert os.environ["PREFECT_API_URL"] == api_url
        # A second call reuses the running server instead of starting another.
        monkeypatch.delenv("PREFECT_API_URL")
        assert prefect_server.ensure_server(port=port) == api_url
        # The CLI's connect step points an already imported Prefect at it (settings are read at import).
        from types import SimpleNamespace

        from prefect.settings import get_current_settings

        from agentic_vla.cli._common import connect_prefect, disconnect_prefect
        monkeypatch.delenv("PREFECT_API_URL")
        try:
            assert connect_prefect(SimpleNamespace(port=port)) == api_url
            assert str(get_current_settings().api.url) == api_url
        finally:
            disconnect_prefect()
    finally:
        stopped = prefect_server.stop_server(port)
    assert stopped
    assert not (tmp_path / "prefect" / f"server-{port}.pid").exists()


def test_stop_server_leaves_a_process_that_is_not_a_prefect_server_alone(tmp_path, monkeypatch):
    # A stale pid file whose number the OS gave to another process must not kill that process.
    import subprocess
    import sys

    monkeypatch.setenv("PREFECT_HOME", str(tmp_path))
    bystander = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
    try:
        (tmp_path / "server-4999.pid").write_text(str(bystander.pid))
        (tmp_path / "server-5000.pid").write_text("half a pid")  # a damaged file is dropped, not an error
        assert prefect_server.stop_server() is False
        assert bystander.poll() is None
        assert not list(tmp_path.glob("server*.pid"))
    finally:
        bystander.kill()
        bystander.wait()


def test_a_configured_server_that_is_down_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", f"http://127.0.0.1:{_free_port()}/api")
    with pytest.raises(RuntimeError, match="does not answer"):
        prefect_server.ensure_server()
