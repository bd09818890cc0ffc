"""``agentic-vla memory``: every action through the real dispatcher, on a real store."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from agentic_vla.cli import main
from memstore_helpers import DIM, make_metadata, make_state_dict


class BagOfWordsEncoder:
    """Stands in for the sentence encoder (whose import alone takes seconds): one random
    direction per word, so instructions that share words are near each other."""

    name, dim = "bag-of-words", DIM

    def encode(self, texts: list[str]) -> np.ndarray:
        rows = []
        for text in texts:
            vector = sum(np.random.default_rng(int(hashlib.sha256(w.encode()).hexdigest()[:8], 16)).normal(size=DIM) for w in text.lower().split())
            rows.append(vector / np.linalg.norm(vector))
        return np.array(rows, dtype=np.float32)


@pytest.fixture
def cli_store(sqlite_location, monkeypatch):
    encoder = BagOfWordsEncoder()
    monkeypatch.setattr("agentic_vla.text_encoder.get_text_encoder", lambda name="default": encoder)
    tasks = [("put the bowl on the plate", 0.9), ("put the bowl in the drawer", 0.4), ("open the top drawer", 0.7)]
    with sqlite_location.open() as store:
        ids = [store.insert(text, encoder.encode([text])[0], make_state_dict(n), make_metadata(n, success_rate=rate), encoder=encoder.name)
               for n, (text, rate) in enumerate(tasks)]
    monkeypatch.setenv("AGENTIC_VLA_MEMORY", sqlite_location.target)  # the default --store
    return sqlite_location.target, ids


def run(capsys, *argv: str) -> tuple[int, str, str]:
    code = main(["memory", *argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_ls_show_stats(cli_store, capsys):
    path, ids = cli_store
    code, out, _ = run(capsys, "ls", "--store", path)
    assert code == 0 and "put the bowl on the plate" in out and out.splitlines()[0].split()[:2] == ["id", "success"]
    code, out, _ = run(capsys, "ls", "--json", "--min-success", "0.5")
    assert code == 0 and [e["id"] for e in json.loads(out)] == [ids[0], ids[2]]
    code, out, _ = run(capsys, "show", str(ids[1]), "--json")
    shown = json.loads(out)
    assert shown["instruction"] == "put the bowl in the drawer" and len(shown["embedding"]) == DIM
    code, out, _ = run(capsys, "stats", "--json")
    stats = json.loads(out)
    assert stats["entries"] == 3 and stats["encoder"] == "bag-of-words" and stats["index"] == "in sync"


def test_query_prune_verify_rebuild(cli_store, capsys):
    path, ids = cli_store
    code, out, _ = run(capsys, "query", "put the bowl on the plate", "-k", "2", "--json")
    hits = json.loads(out)
    assert code == 0 and hits[0]["id"] == ids[0] and hits[0]["cosine"] == pytest.approx(1.0, abs=1e-5) and len(hits) == 2

    code, out, _ = run(capsys, "prune", "--capacity", "2", "--dry-run", "--json")
    plan = json.loads(out)
    assert code == 0 and plan["dry_run"] and len(plan["removed"]) == 1 and str(plan["removed"][0]) in plan["reasons"]
    code, out, _ = run(capsys, "prune", "--capacity", "2")
    assert code == 0 and out.startswith("removed 1 entries, keeping 2")

    code, out, _ = run(capsys, "verify")
    assert (code, out.strip()) == (0, "ok: no problems found")
    (Path(path) / "weights" / "index.faiss").write_bytes(b"broken")
    code, out, _ = run(capsys, "verify", "--json")
    assert code == 1 and json.loads(out)["problems"][0]["kind"] == "index"
    code, out, _ = run(capsys, "rebuild-index")
    assert code == 0 and out.strip() == "index rebuilt: 2 vectors"
    assert run(capsys, "verify")[0] == 0


def test_errors_are_one_line_and_exit_2(cli_store, tmp_path, capsys):
    path, _ = cli_store
    code, _, err = run(capsys, "show", "999", "--store", path)
    assert code == 2 and err.strip() == "error: no entry with id 999"
    code, _, err = run(capsys, "ls", "--store", str(tmp_path / "missing"))
    assert code == 2 and err.startswith("error: no memory store at")
    code, _, err = run(capsys, "prune", "--capacity", "-1")
    assert code == 2 and "capacity must be an int >= 0" in err
    assert run(capsys)[0] == 2  # bare `memory` prints its help
