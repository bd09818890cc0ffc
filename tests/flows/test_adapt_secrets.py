"""A key never reaches a file, a log, an artifact or the Prefect database: one real adapt run under
Prefect's harness whose LLM decomposer and HTTP progress critic talk, with a key, to a real server
on 127.0.0.1; afterwards the key is grepped for in the run folder, the memory, every artifact, every
log record and flow-run parameter, and the Prefect database file itself."""

from __future__ import annotations

import asyncio
import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from agentic_vla.rl.rewards import RewardConfig
from agentic_vla.rl.update import GRPOConfig
from flows.adapt_config import AdaptRunConfig

SECRET = "sk-adapt-secret-0123456789-DoNotLeak"


class KeyedServer:
    """/v1/chat/completions answers a non-plan (the decomposer falls back), /progress answers
    valid progress; both record the Authorization header they were sent."""

    def __init__(self):
        self.authorizations: list[str] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):  # noqa: N802
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
                outer.authorizations.append(self.headers.get("Authorization", ""))
                if self.path.endswith("/chat/completions"):
                    reply = {"choices": [{"message": {"content": f"no plan, but your key is {self.headers.get('Authorization')}"}}]}
                else:
                    reply = {"progress": [0.5] * len(body["subgoals"])}
                data = json.dumps(reply).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True).start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


def files_containing(root: Path, needle: bytes) -> list[str]:
    return [str(p) for p in root.rglob("*") if p.is_file() and needle in p.read_bytes()]


def test_no_key_in_run_folder_memory_artifacts_logs_or_prefect_database(prefect_harness, base_checkpoint, tmp_path,
                                                                         monkeypatch, capfd, caplog):
    from prefect import get_client
    from prefect.settings import get_current_settings

    from agentic_vla.critics import CriticConfig
    from agentic_vla.decomposers import DecomposerConfig
    from flows.adapt import adapt_flow

    monkeypatch.setenv("ADAPT_TEST_KEY", SECRET)
    server = KeyedServer()
    run_dir, memory = tmp_path / "run", tmp_path / "memory"
    try:
        config = AdaptRunConfig(
            task="robosuite/lift", base_checkpoint=base_checkpoint, run_dir=str(run_dir), memory=str(memory),
            iterations=1, grpo=GRPOConfig(group_size=2, batch_size=4, epochs=1), reward=RewardConfig(kind="ars"),
            decomposer=DecomposerConfig(backend="llm", url=server.url + "/v1", model="m", api_key_env="ADAPT_TEST_KEY",
                                        timeout_s=5.0),
            critic=CriticConfig("http", {"url": server.url + "/progress", "api_key_env": "ADAPT_TEST_KEY",
                                         "fallback": "none", "timeout_s": 5.0}),
            explorer=None, eval_episodes=1, eval_before=False, insert_threshold=0.0, workers=0, max_steps=16)
        result = adapt_flow(config)
    finally:
        server.close()
    assert f"Bearer {SECRET}" in server.authorizations  # the key was used, on both endpoints
    assert len(server.authorizations) >= 2 and result["memory_entry"] is not None

    needle = SECRET.encode()
    assert files_containing(run_dir, needle) == []
    assert files_containing(memory, needle) == []

    async def records():
        async with get_client() as client:
            runs = await client.read_flow_runs()
            return runs, await client.read_artifacts(), await client.read_logs(), await client.read_task_runs()

    runs, artifacts, logs, task_runs = asyncio.run(records())
    ours = [r for r in runs if r.parameters.get("config", {}).get("run_dir") == str(run_dir)]
    assert ours, "the run's flow-run record"
    for thing in [*ours, *artifacts, *logs, *task_runs]:
        assert SECRET not in thing.model_dump_json()
    url = get_current_settings().server.database.connection_url.get_secret_value()
    database = Path(url.split("///", 1)[1])
    for path in database.parent.glob(database.name + "*"):  # the database, its WAL and shared memory
        assert needle not in path.read_bytes(), path
    out, err = capfd.readouterr()
    assert SECRET not in out + err and SECRET not in caplog.text
