"""The decomposition protocol (Table 7): sub-goal quality of every decomposer on the 20 oracle
instructions (an LLM arm against a scripted OpenAI-compatible server on 127.0.0.1), and the smoke
profile end to end under Prefect's harness, writing every field the README table reads."""

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from ops.bench.decomposition_metrics import load_oracle
from ops.bench.protocols import decomposition
from ops.bench.protocols.base import README_FIELDS, missing_readme_fields

GARBLED = "libero_goal/7"  # the scripted server answers this one with prose instead of JSON


class OracleModelServer:
    """Answers each chat request with the oracle's sub-goals for the instruction it names (a
    perfect planner), except the GARBLED task's, which gets an answer that is not JSON."""

    def __init__(self) -> None:
        oracle = load_oracle()
        plans = {e.instruction: [s.to_dict() for s in e.subgoals] for e in oracle.values()}
        garbled = oracle[GARBLED].instruction
        self.requests = 0
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 (http.server's naming)
                body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))))
                server.requests += 1
                instruction = body["messages"][-1]["content"].removeprefix("Instruction: ").strip()
                content = "Sure! First reach the stove." if instruction == garbled else json.dumps(plans[instruction])
                reply = json.dumps({"id": "x", "object": "chat.completion", "model": "oracle",
                                    "choices": [{"index": 0, "finish_reason": "stop",
                                                 "message": {"role": "assistant", "content": content}}]}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(reply)))
                self.end_headers()
                self.wfile.write(reply)

            def log_message(self, *args) -> None:
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


def test_llm_arm_only_with_a_server(monkeypatch):
    monkeypatch.delenv(decomposition.LLM_URL_ENV, raising=False)
    assert decomposition.llm_settings() is None and decomposition.decomposers(None) == ["none", "fixed3", "rule"]
    monkeypatch.setenv(decomposition.LLM_URL_ENV, "http://127.0.0.1:9/v1")
    monkeypatch.setenv(decomposition.LLM_MODEL_ENV, "qwen")
    llm = decomposition.llm_settings()
    assert llm == {"url": "http://127.0.0.1:9/v1", "model": "qwen"} and decomposition.decomposers(llm)[-1] == "llm"
    config = decomposition.decomposer_config("llm", llm)
    assert config.backend == "llm" and config.fallback is False  # a failed answer must not become the rule plan


def test_subgoal_quality_of_every_decomposer_on_the_oracle_instructions():
    with OracleModelServer() as server:
        llm = {"url": server.url, "model": "oracle"}
        quality = decomposition.subgoal_quality(["none", "fixed3", "rule", "llm"], llm)
    assert quality["instructions"] == 20 and server.requests == 20
    summary = quality["summary"]
    assert summary["none"]["n_predicted_mean"] == 1.0  # one sub-goal: the instruction
    assert summary["fixed3"]["n_predicted_mean"] == 3.0
    assert summary["none"]["coverage"] < summary["fixed3"]["coverage"] < summary["rule"]["coverage"]
    assert summary["none"]["exact_sequence"] == 0.0
    # The scripted server returns the oracle's plan for 19 instructions and prose for one: that one
    # is an error with no sub-goals (no silent fallback to the rule parser), the rest match exactly.
    assert summary["llm"]["errors"] == 1
    assert summary["llm"]["exact_sequence"] == pytest.approx(19 / 20)
    failed = [r for r in quality["per_instruction"] if r["decomposer"] == "llm" and r["error"]]
    assert [r["task"] for r in failed] == [GARBLED] and failed[0]["predicted"] == [] and failed[0]["coverage"] == 0.0


def test_smoke_profile_writes_every_field_the_readme_reads(prefect_harness, make_ctx, monkeypatch):
    monkeypatch.delenv(decomposition.LLM_URL_ENV, raising=False)
    ctx = make_ctx("decomposition")
    payload = decomposition.run(ctx)
    data = json.loads((ctx.out_dir / "decomposition.json").read_text())
    assert missing_readme_fields("decomposition", data) == []  # base.README_FIELDS' list
    # ... and the protocol's own, fuller list, which base.README_FIELDS should adopt.
    assert set(README_FIELDS["decomposition"]) <= set(decomposition.README_FIELDS)
    monkeypatch.setitem(README_FIELDS, "decomposition", decomposition.README_FIELDS)
    assert missing_readme_fields("decomposition", data) == []
    assert [r["decomposer"] for r in payload["rows"]] == ["none", "fixed3", "rule"]
    assert payload["downstream_tasks"] == ["robosuite/lift"]
    for row in payload["rows"]:
        assert row["success"]["n"] == 1 and 0.0 <= row["success"]["mean"] <= 1.0
    # The adapt runs used each decomposer's own plan: one sub-goal without decomposition, three for fixed3.
    used = {r["decomposer"]: r["subgoals_used"]["robosuite/lift"] for r in payload["rows"]}
    assert used["none"] == 1 and used["fixed3"] == 3 and used["rule"] >= 3
    assert (ctx.out_dir / "decomposition.md").read_text().count("| ") > 3
    assert (ctx.out_dir / "decomposition_coverage_success.png").is_file()
    assert data["profile"]["name"] == "smoke" and data["cuts"]
