"""Several processes writing to one store at once lose nothing and never fail on a locked database."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from memstore_helpers import assert_consistent, child_env

CHILD = str(Path(__file__).with_name("memstore_child.py"))
WRITERS, PER_WRITER = 3, 12


def test_concurrent_inserts_from_several_processes(location):
    # The store does not exist yet: the writers also race to create it and migrate its schema.
    extra = ["--weights-dir", location.weights_dir] if location.weights_dir else []
    children = [
        subprocess.Popen([sys.executable, CHILD, location.target, *extra, "insert", "--seed", str(seed), "--count", str(PER_WRITER)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=child_env())
        for seed in range(1, WRITERS + 1)
    ]
    inserted = []
    for child in children:
        out, err = child.communicate(timeout=120)
        assert child.returncode == 0, err
        inserted += json.loads(out.splitlines()[-1])
    assert len(set(inserted)) == WRITERS * PER_WRITER

    store = location.open()
    assert sorted(e.id for e in store.query()) == sorted(inserted)
    assert {e.instruction for e in store.query()} == {f"child {s} entry {n}" for s in range(1, WRITERS + 1) for n in range(PER_WRITER)}
    assert_consistent(store)  # includes: the index equals the database
    store.close()
