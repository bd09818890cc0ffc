"""A process killed anywhere inside an insert or a delete leaves a store that ``verify(repair=True)``
brings back to its invariants: no entry without weights, no unreferenced file, index = database."""

from __future__ import annotations

import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from memory_store._crash import CRASH_ENV, CRASH_EXIT_CODE, POINTS
from memstore_helpers import assert_consistent, child_env, make_embedding, make_metadata, make_state_dict

CHILD = str(Path(__file__).with_name("memstore_child.py"))
INSERT_POINTS = [p for p in POINTS if p != "delete_unlinked"]
COMMITTED_AT = INSERT_POINTS.index("committed")


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    """A store with two entries (the second one's file shared with nobody), closed."""
    from memory_store import MemoryStore

    path = tmp_path_factory.mktemp("template") / "store"
    rng = np.random.default_rng(60)
    with MemoryStore(path) as store:
        store.insert("kept", make_embedding(rng), make_state_dict(0), make_metadata())
        store.insert("to delete", make_embedding(rng), make_state_dict(1), make_metadata())
    return path


def run_children(commands: dict[str, tuple[list[str], dict[str, str]]]) -> dict[str, subprocess.CompletedProcess]:
    """Run the children at once (each on its own store) and wait for all."""
    running = {key: subprocess.Popen([sys.executable, CHILD, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
               for key, (args, env) in commands.items()}
    results = {}
    for key, child in running.items():
        out, err = child.communicate(timeout=120)
        results[key] = subprocess.CompletedProcess(child.args, child.returncode, out, err)
    return results


def test_crash_at_every_point_of_insert_and_delete_is_repaired(template, tmp_path):
    from memory_store import MemoryStore

    commands = {}
    for point in POINTS:
        shutil.copytree(template, tmp_path / point)
        action = ["delete", "2"] if point == "delete_unlinked" else ["insert", "--seed", "7", "--count", "1"]
        commands[point] = ([str(tmp_path / point), *action], child_env(**{CRASH_ENV: point}))
    results = run_children(commands)

    for point, result in results.items():
        assert result.returncode == CRASH_EXIT_CODE, f"{point}: the child did not reach its crash point: {result.stderr}"
        with MemoryStore(tmp_path / point) as store:
            store.verify(repair=True)
            assert_consistent(store)
            instructions = sorted(e.instruction for e in store.query())
            if point == "delete_unlinked":  # the file went first, so repair finishes the delete
                assert instructions == ["kept"], point
            elif INSERT_POINTS.index(point) >= COMMITTED_AT:  # committed: the entry is there to stay
                assert instructions == ["child 7 entry 0", "kept", "to delete"], point
                new = next(e for e in store.query() if e.instruction == "child 7 entry 0")
                assert store.retrieve(new.embedding, k=1)[0].id == new.id
            else:  # not committed: as if the insert never began
                assert instructions == ["kept", "to delete"], point
            assert not [p for p in store.weights_dir.rglob("*") if p.name.startswith(".tmp-")], point


def test_sigkill_at_random_moments_during_inserts(template, tmp_path):
    from memory_store import MemoryStore

    path = tmp_path / "store"
    shutil.copytree(template, path)
    rng = random.Random(61)
    count = 2
    for round_ in range(3):
        child = subprocess.Popen([sys.executable, CHILD, str(path), "loop", "--seed", str(round_ + 1)],
                                 env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert child.stdout.readline().strip() == "ready", child.stderr.read()
        time.sleep(rng.uniform(0.05, 0.3))
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=30)
        with MemoryStore(path) as store:
            store.verify(repair=True)
            assert_consistent(store)
            assert len(store) >= count  # nothing committed was lost
            count = len(store)
