"""The local Prefect server the flows report to.

Prefect's ephemeral mode (no server) starts a throw-away server per process and lost task-run
records in our measurements (5 of 50 stored), so every CLI command that runs a flow first ensures
a real server: the one ``PREFECT_API_URL`` names, or one this module starts on 127.0.0.1.

The server keeps its own SQLite database under ``PREFECT_HOME`` (default
``~/.cache/agentic-vla/prefect``); the experience memory never shares it (Prefect's SQLite logs
lock errors under concurrency). Analytics are off: telemetry fails offline.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 4200


def prefect_home() -> Path:
    return Path(os.environ.get("PREFECT_HOME", Path.home() / ".cache" / "agentic-vla" / "prefect"))


def quiet_prefect_environment() -> None:
    """Settings every process that talks to Prefect should have here."""
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_HOME", str(prefect_home()))
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


def is_healthy(api_url: str, timeout: float = 2.0) -> bool:
    try:
        with urllib.request.urlopen(f"{api_url.rstrip('/')}/health", timeout=timeout) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def ensure_server(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, timeout: float = 90.0) -> str:
    """Return the API URL of a healthy Prefect server, starting one in the background if needed.

    The server outlives this process (it is the UI users keep open); ``stop_server`` (``agentic-vla
    ui --stop``) ends it.
    """
    quiet_prefect_environment()
    configured = os.environ.get("PREFECT_API_URL")
    if configured:
        if not is_healthy(configured):
            raise RuntimeError(f"PREFECT_API_URL={configured} does not answer /health; start that server "
                               "or unset PREFECT_API_URL to let agentic-vla start a local one")
        return configured
    api_url = f"http://{host}:{port}/api"
    if not is_healthy(api_url):
        home = prefect_home()
        home.mkdir(parents=True, exist_ok=True)
        log = open(home / "server.log", "ab")
        env = dict(os.environ, PREFECT_SERVER_ANALYTICS_ENABLED="false", PREFECT_UI_API_URL=api_url)
        process = subprocess.Popen(
            [sys.executable, "-m", "prefect", "server", "start", "--host", host, "--port", str(port)],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env, start_new_session=True,
        )
        _pid_file(port).write_text(str(process.pid))
        deadline = time.monotonic() + timeout
        while not is_healthy(api_url):
            if process.poll() is not None:
                raise RuntimeError(f"the Prefect server exited with code {process.returncode}; see {home / 'server.log'}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the Prefect server did not become healthy within {timeout:.0f} s; "
                                   f"see {home / 'server.log'}")
            time.sleep(0.5)
    os.environ["PREFECT_API_URL"] = api_url
    return api_url


def ui_url(api_url: str) -> str:
    return api_url[: -len("/api")] if api_url.endswith("/api") else api_url


def _pid_file(port: int) -> Path:
    # One file per port: two commands on different ports (``--port``) each start a server, and a
    # single shared file would forget the first one, which then could not be stopped.
    return prefect_home() / f"server-{port}.pid"


def _is_prefect_server(pid: int) -> bool:
    """Whether ``pid`` is still a Prefect server (a stale pid file's number may name another process)."""
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # gone, or no /proc (macOS): fall back to "it is ours" only if it exists
        try:
            os.kill(pid, 0)
        except OSError:
            return False
        return True
    return b"prefect" in cmdline and b"server" in cmdline


def stop_server(port: int | None = None) -> bool:
    """Stop the server ``ensure_server`` started on ``port`` (every one it started if None).

    True if at least one was stopped. Only servers this module started are touched: their pids
    are in ``PREFECT_HOME/server-<port>.pid``; a server started by hand or named by
    ``PREFECT_API_URL`` is left alone.
    """
    import signal

    home = prefect_home()
    # "server*.pid" also matches "server.pid", the single file of earlier versions.
    pid_files = [_pid_file(port)] if port is not None else sorted(home.glob("server*.pid"))
    stopped = False
    for pid_file in pid_files:
        if not pid_file.exists():
            continue
        text = pid_file.read_text().strip()
        pid_file.unlink()
        if not text.isdigit() or not _is_prefect_server(int(text)):
            continue  # a damaged file or a stale pid: nothing of ours to stop
        pid = int(text)
        try:
            os.killpg(pid, signal.SIGTERM)
        except ProcessLookupError:
            continue
        stopped = True
    return stopped
