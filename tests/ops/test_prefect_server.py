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
        stopped = prefect_server.stop_server()
    assert stopped


def test_a_configured_server_that_is_down_is_a_clear_error(monkeypatch):
    monkeypatch.setenv("PREFECT_API_URL", f"http://127.0.0.1:{_free_port()}/api")
    with pytest.raises(RuntimeError, match="does not answer"):
        prefect_server.ensure_server()
