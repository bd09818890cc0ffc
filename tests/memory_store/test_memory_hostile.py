"""A store is untrusted input: rows that point outside, links, foreign files, NaN bytes, a full
disk, a read-only medium and a location that does not exist. Real SQLite, FAISS and files."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import subprocess
import uuid
from pathlib import Path

import numpy as np
import pytest
import sqlalchemy as sa
import torch
from safetensors.torch import save as safetensors_save

from agentic_vla.cli import main
from memory_store import CorruptEntryError, InvalidInputError, MemoryStore, StoreNotFoundError, fingerprint, schema
from memory_store.errors import StorageError, StoreNotWritableError
from memstore_helpers import DIM, make_embedding, make_metadata, make_state_dict

FP = fingerprint(make_state_dict(0))


def edit_row(store: MemoryStore, entry_id: int, **values) -> None:
    """Change a row behind the store's back, as a hostile or damaged database would hold it (the
    generation moves on, so that the index is re-checked as after any write)."""
    with store._db.engine.begin() as conn:
        conn.execute(sa.update(schema.entries).where(schema.entries.c.id == entry_id).values(**values))
        conn.execute(sa.update(schema.store_state).values(generation=schema.store_state.c.generation + 1))
    store.rebuild_index()


@pytest.fixture
def three(sqlite_location):
    store = sqlite_location.open()
    rng = np.random.default_rng(70)
    embeddings = [make_embedding(rng) for _ in range(3)]
    ids = [store.insert(f"task {i}", e, make_state_dict(i), make_metadata(i)) for i, e in enumerate(embeddings)]
    yield store, ids, embeddings
    store.close()


def weights_file(store: MemoryStore, entry_id: int) -> Path:
    return store.weights_dir / store.get(entry_id).weights.path


# ----------------------------------------------------------------------------- rows pointing outside

@pytest.mark.parametrize("pointer", ["absolute", "dotdot", "bad sha"])
def test_a_row_pointing_outside_never_reads_or_deletes_there(three, tmp_path, pointer):
    store, (bad, good1, good2), embeddings = three
    victim = tmp_path / "victim.safetensors"
    shutil.copy(weights_file(store, bad), victim)  # a file outside the store, even a valid weights file
    original = victim.read_bytes()
    if pointer == "absolute":
        edit_row(store, bad, weights_path=str(victim))
    elif pointer == "dotdot":
        edit_row(store, bad, weights_path="../../victim.safetensors")
    else:
        edit_row(store, bad, weights_sha256="../../../victim", weights_path="../../victim.safetensors")

    with pytest.raises(CorruptEntryError, match="never followed|not a sha256"):
        store.load_state_dict(bad)
    assert store.get(bad).quarantine_reason is not None
    ws = store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP)
    assert sorted(i for i, _ in ws.neighbors) == [good1, good2]
    edit_row(store, bad, quarantined_at=None, quarantine_reason=None)  # healthy again, for prune and verify
    expected = ["bad_path"] + (["orphan_file"] if pointer == "bad sha" else [])  # its real file lost its row
    assert [p.kind for p in store.verify().problems] == expected
    store.prune(capacity=0)  # deletes every row, and the files the rows' sha256 name inside the store
    store.delete(store.insert("again", embeddings[0], make_state_dict(9), make_metadata()))
    assert victim.is_file() and victim.read_bytes() == original
    assert len(store) == 0 and store.verify(repair=True) and store.verify().ok


def test_verify_repair_quarantines_a_bad_path_without_touching_any_file(three, tmp_path):
    store, (bad, *_), _ = three
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    edit_row(store, bad, weights_path=str(victim))
    report = store.verify(repair=True)
    assert [p.kind for p in report.problems] == ["bad_path"]
    assert victim.read_text() == "keep me" and store.get(bad).quarantine_reason is not None
    assert store.verify().ok


# ----------------------------------------------------------------------------- links and special files

def test_a_symlinked_subfolder_is_never_followed_nor_emptied(three, tmp_path):
    store, (bad, good1, good2), embeddings = three
    sub = weights_file(store, bad).parent
    elsewhere = tmp_path / "elsewhere"
    shutil.move(sub, elsewhere)
    os.symlink(elsewhere, sub)
    decoy = elsewhere / ("0" * 64 + ".safetensors")  # looks like an orphan weights file
    decoy.write_bytes(b"the user's data")
    before = sorted(p.name for p in elsewhere.iterdir())

    with pytest.raises(CorruptEntryError, match="symbolic link"):
        store.load_state_dict(bad)
    edit_row(store, bad, quarantined_at=None, quarantine_reason=None)
    kinds = sorted(p.kind for p in store.verify().problems)
    assert kinds == ["bad_file", "foreign_file"]
    store.verify(repair=True)
    store.prune(capacity=0)
    assert sorted(p.name for p in elsewhere.iterdir()) == before and decoy.read_bytes() == b"the user's data"


@pytest.mark.parametrize("kind", ["symlink", "fifo", "directory"])
def test_a_weights_file_that_is_a_link_or_special_file_is_refused_without_hanging(three, tmp_path, kind):
    store, (bad, good1, good2), embeddings = three
    path = weights_file(store, bad)
    copy = tmp_path / "copy.safetensors"
    shutil.copy(path, copy)
    path.unlink()
    if kind == "symlink":
        os.symlink(copy, path)  # a link to a byte-identical file outside: still never read
    elif kind == "fifo":
        os.mkfifo(path)  # opening it for reading would block forever without O_NONBLOCK
    else:
        path.mkdir()
    ws = store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP)
    assert bad not in [i for i, _ in ws.neighbors] and bad in [i for i, _ in ws.skipped]
    edit_row(store, bad, quarantined_at=None, quarantine_reason=None)
    with pytest.raises(CorruptEntryError, match="symbolic link|not a regular file|cannot be opened"):
        store.load_state_dict(bad)
    assert copy.is_file()


def test_index_and_lock_file_links_are_not_followed(three, tmp_path):
    store, ids, embeddings = three
    outside_index = tmp_path / "not-an-index"
    outside_index.write_bytes(b"precious")
    target_of_lock = tmp_path / "created-through-the-lock-link"
    index = store.weights_dir / "index.faiss"
    lock = store.weights_dir / "index.faiss.lock"
    index.unlink()
    lock.unlink()
    os.symlink(outside_index, index)
    os.symlink(target_of_lock, lock)
    fresh = MemoryStore(Path(store.weights_dir).parent, create=False)
    assert [h.id for h in fresh.retrieve(embeddings[0], k=1)] == [ids[0]]  # rebuilt in memory
    fresh.insert("one more", make_embedding(np.random.default_rng(71)), make_state_dict(5), make_metadata())
    assert outside_index.read_bytes() == b"precious" and not target_of_lock.exists()
    fresh.close()


# ----------------------------------------------------------------------------- foreign and damaged content

def test_a_plain_safetensors_file_with_a_matching_hash_is_refused(three):
    store, (bad, good1, good2), embeddings = three
    import hashlib

    data = safetensors_save(make_state_dict(0))  # no store header
    sha = hashlib.sha256(data).hexdigest()
    relpath = f"{sha[:2]}/{sha}.safetensors"
    (store.weights_dir / sha[:2]).mkdir(exist_ok=True)
    (store.weights_dir / relpath).write_bytes(data)
    edit_row(store, bad, weights_sha256=sha, weights_path=relpath, weights_check=None)
    with pytest.raises(CorruptEntryError, match="not a memory-store weights file"):
        store.load_state_dict(bad)
    ws = store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP)
    assert sorted(i for i, _ in ws.neighbors) == [good1, good2]
    edit_row(store, bad, quarantined_at=None, quarantine_reason=None)
    assert [p.kind for p in store.verify().problems] == ["bad_file", "orphan_file"]  # the entry's own file lost its row


@pytest.mark.parametrize("blob", [
    np.full(DIM, np.nan, dtype=np.float32).tobytes(),  # NaN bytes
    np.full(DIM, 1e-30, dtype=np.float32).tobytes(),  # the float32 norm underflows to 0
    np.full(DIM, 1e-45, dtype=np.float32).tobytes(),  # denormal
    b"\x00\x01\x02",  # not even float32
], ids=["nan", "underflow", "denormal", "short"])
def test_an_unusable_stored_embedding_stays_out_and_repair_converges(three, blob):
    store, (bad, good1, good2), embeddings = three
    edit_row(store, bad, embedding=blob)
    store.rebuild_index()
    hits = store.retrieve(embeddings[bad - 1], k=3)
    assert sorted(h.id for h in hits) == [good1, good2] and all(np.isfinite(h.cosine) for h in hits)
    ws = store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP)
    assert all(torch.isfinite(t).all() for t in ws.state_dict.values() if t.is_floating_point())
    assert sorted(e.id for e in store.query()) == [bad, good1, good2]  # still listed
    plan = store.prune(capacity=1, dry_run=True)
    assert bad not in plan.kept and bad not in plan.removed
    assert [p.kind for p in store.verify().problems] == ["bad_embedding"]
    store.verify(repair=True)
    assert store.verify().ok and store.get(bad).quarantine_reason is not None


def test_invalid_stored_metadata_still_lists_and_is_quarantined_by_repair(three, capsys, sqlite_location):
    store, (bad, *_), _ = three
    edit_row(store, bad, success_rate=7.5, tags=["not", "a", "dict"])
    assert main(["memory", "ls", "--store", sqlite_location.target]) == 0
    assert "task 0" in capsys.readouterr().out
    assert [p.kind for p in store.verify().problems] == ["bad_row"]
    store.verify(repair=True)
    assert store.verify().ok and store.get(bad).quarantine_reason.startswith(f"entry {bad}: stored metadata is invalid")


def test_a_corrupted_file_is_never_served_by_warm_start_even_when_checked_during_the_mix(three):
    store, (bad, good1, good2), embeddings = three
    path = weights_file(store, bad)
    data = bytearray(path.read_bytes())
    data[-3] ^= 0x40
    path.write_bytes(bytes(data))
    ws = store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP)
    assert sorted(i for i, _ in ws.neighbors) == [good1, good2]
    assert any(i == bad and "check value" in why for i, why in ws.skipped)
    expected = store.warm_start(embeddings[bad - 1], k=2, fingerprint=FP)
    for name, tensor in ws.state_dict.items():
        assert torch.equal(tensor, expected.state_dict[name])


# ----------------------------------------------------------------------------- bad input, nothing written

@pytest.mark.parametrize("field, value, message", [
    ("instruction", "put the \udc80 bowl", "not valid text"),
    ("instruction", "nul\x00inside", "NUL"),
    ("metadata", {"success_rate": 0.5, "iterations": 1, "tags": {"k": "\ud800"}}, "tags must be valid text"),
    ("embedding", np.full(DIM, 1e-30, dtype=np.float32), "norm underflows"),
    ("embedding", np.full(DIM, 1e-45, dtype=np.float32), "norm underflows"),
    ("encoder", "e" * 201, "at most 200"),
    ("metadata", {"success_rate": 0.5, "iterations": 2**40}, "iterations must be at most"),
])
def test_text_and_underflow_are_refused_before_any_file_is_written(sqlite_location, field, value, message):
    store = sqlite_location.open()
    args = dict(instruction="fine", embedding=make_embedding(np.random.default_rng(1)), state_dict=make_state_dict(3),
                metadata=make_metadata())
    kwargs = {}
    if field == "encoder":
        kwargs["encoder"] = value
    else:
        args[field] = value
    with pytest.raises(InvalidInputError, match=message):
        store.insert(**args, **kwargs)
    assert not list(store.weights_dir.rglob("*.safetensors")) and len(store) == 0
    store.close()


# ----------------------------------------------------------------------------- full disk

@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    path.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or 'mount failed'}): full-disk and read-only tests need one")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(folder: Path, leave_bytes: int) -> Path:
    """Fill the file system of ``folder`` up to ``leave_bytes`` free."""
    ballast = folder / f"ballast-{uuid.uuid4().hex[:6]}"
    free = shutil.disk_usage(folder).free - leave_bytes
    with open(ballast, "wb") as f:
        try:
            f.write(b"\0" * max(0, free))
        except OSError:
            pass
    return ballast


def test_full_disk_while_writing_weights_leaves_nothing_and_says_so(tmp_path):
    with tmpfs(tmp_path / "disk", "3m") as disk:
        store = MemoryStore(disk / "store")
        rng = np.random.default_rng(72)
        store.insert("first", make_embedding(rng), make_state_dict(0), make_metadata())
        ballast = fill(disk, 0)
        big = {"w": torch.randn(512, 512)}  # 1 MB: cannot fit
        with pytest.raises(StorageError, match="No space left on device.*unchanged|nothing was stored"):
            store.insert("second", make_embedding(rng), big, make_metadata())
        assert len(store) == 1 and len(list(store.weights_dir.rglob("*.safetensors"))) == 1
        assert not [p for p in store.weights_dir.rglob(".tmp-*")]
        ballast.unlink()
        store.insert("second", make_embedding(rng), big, make_metadata())
        assert len(store) == 2 and store.verify().ok
        store.close()


def test_full_disk_while_saving_the_index_still_returns_the_id_and_stores_once(tmp_path, caplog):
    with tmpfs(tmp_path / "disk", "64m") as disk:
        store = MemoryStore(disk / "store")
        rng = np.random.default_rng(73)
        dim = 384
        tiny = {"w": torch.ones(2)}
        store.insert_many([(f"task {i}", rng.normal(size=dim), tiny, make_metadata()) for i in range(4000)])  # 6 MB index
        ballast = fill(disk, 600_000)  # room for a row and a tiny file, not for a new 6 MB index
        with caplog.at_level(logging.WARNING, logger="memory_store"):
            new_id = store.insert("late", rng.normal(size=dim), {"w": torch.full((2,), 3.0)}, make_metadata())
        assert "index" in caplog.text and "could not be" in caplog.text
        assert len(store) == 4001 and store.get(new_id).instruction == "late"  # stored once: no retry needed
        assert store.retrieve(store.get(new_id).embedding, k=1)[0].id == new_id
        ballast.unlink()
        assert [p.kind for p in store.verify(repair=True).problems] == ["index"]
        assert store.verify().ok
        store.close()


# ----------------------------------------------------------------------------- read-only store

def test_a_read_only_store_serves_every_read_and_refuses_writes_in_one_line(tmp_path, capsys):
    with tmpfs(tmp_path / "ro", "16m") as disk:
        rng = np.random.default_rng(74)
        embeddings = [make_embedding(rng) for _ in range(3)]
        with MemoryStore(disk / "store") as store:
            ids = [store.insert(f"task {i}", e, make_state_dict(i), make_metadata(i)) for i, e in enumerate(embeddings)]
        subprocess.run(["mount", "-o", "remount,ro", str(disk)], check=True)
        store = MemoryStore(disk / "store", create=False)
        assert store.read_only
        assert [h.id for h in store.retrieve(embeddings[1], k=1)] == [ids[1]]
        assert store.warm_start(embeddings[1], k=3, fingerprint=FP)
        assert torch.equal(store.load_state_dict(ids[2])["encoder.weight"], make_state_dict(2)["encoder.weight"])
        assert store.verify().ok and store.stats()["entries"] == 3
        with pytest.raises(StoreNotWritableError, match="read-only"):
            store.insert("more", embeddings[0], make_state_dict(5), make_metadata())
        store.close()
        for action in (["ls"], ["stats"], ["verify"], ["show", str(ids[0])]):
            assert main(["memory", *action, "--store", str(disk / "store")]) == 0, action
        capsys.readouterr()
        assert main(["memory", "verify", "--repair", "--store", str(disk / "store")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "read-only" in err


# ----------------------------------------------------------------------------- a location that does not exist

def test_a_store_url_that_does_not_exist_is_an_error_and_creates_nothing(tmp_path, capsys):
    db = tmp_path / "typo.db"
    with pytest.raises(StoreNotFoundError, match="does not exist"):
        MemoryStore(f"sqlite:///{db}", weights_dir=tmp_path / "weights", create=False)
    assert main(["memory", "ls", "--store", f"sqlite:///{db}", "--weights-dir", str(tmp_path / "weights")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and not db.exists()
    empty = tmp_path / "empty.db"
    sa.create_engine(f"sqlite:///{empty}").connect().close()  # a database, but no store in it
    (tmp_path / "weights").mkdir()
    with pytest.raises(StoreNotFoundError, match="holds no memory store"):
        MemoryStore(f"sqlite:///{empty}", weights_dir=tmp_path / "weights", create=False)
    with sa.create_engine(f"sqlite:///{empty}").connect() as conn:
        assert sa.inspect(conn).get_table_names() == []


@pytest.mark.parametrize("where", ["header", "data"])
def test_a_file_corrupted_after_it_was_read_once_is_still_never_served(three, where):
    store, (bad, good1, good2), embeddings = three
    assert len(store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP).neighbors) == 3  # layouts now remembered
    path = weights_file(store, bad)
    data = bytearray(path.read_bytes())
    data[20 if where == "header" else -5] ^= 0x01
    path.write_bytes(bytes(data))
    ws = store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP)
    assert sorted(i for i, _ in ws.neighbors) == [good1, good2]
    with pytest.raises(CorruptEntryError):
        store.load_state_dict(bad)


def test_random_retrieval_replaces_a_corrupt_draw_and_a_healthy_store_draws_as_before(tmp_path):
    from agentic_vla.policy import TinyVLAConfig, make_policy
    from tasks.memorize import memorize_policy
    from tasks.retrieve import retrieve_warm_start

    memory = str(tmp_path / "memory")
    stored = [make_policy(TinyVLAConfig()) for _ in range(3)]
    for n, (policy, text) in enumerate(zip(stored, ["lift the cube", "open the drawer", "stack the blocks"])):
        memorize_policy(policy, text, memory, 0.5, 1, 1, {"n": n}, threshold=0.1)
    before = retrieve_warm_start(make_policy(TinyVLAConfig()), "lift the cube", memory, k=2, mode="random", seed=3)
    victim = before.neighbours[0].id
    with MemoryStore(memory) as store:
        path = store.weights_dir / store.get(victim).weights.path
    data = bytearray(path.read_bytes())
    data[-1] ^= 0x10
    path.write_bytes(bytes(data))
    after = retrieve_warm_start(make_policy(TinyVLAConfig()), "lift the cube", memory, k=2, mode="random", seed=3)
    assert after.warm and len(after.neighbours) == 2 and victim not in [n.id for n in after.neighbours]
    assert before.neighbours[1].id in [n.id for n in after.neighbours]


def test_a_file_whose_header_holds_another_architecture_than_its_row_is_refused(three):
    import hashlib

    from memory_store.blobs import check_digest, encode

    store, (bad, good1, good2), embeddings = three
    other = make_state_dict(0, hidden=3)  # a valid store file, of another shape, under a consistent row
    data = encode(other, list(other), base=None)
    sha = hashlib.sha256(data).hexdigest()
    (store.weights_dir / sha[:2]).mkdir(exist_ok=True)
    (store.weights_dir / sha[:2] / f"{sha}.safetensors").write_bytes(data)
    edit_row(store, bad, weights_sha256=sha, weights_path=f"{sha[:2]}/{sha}.safetensors", weights_check=check_digest(data))
    ws = store.warm_start(embeddings[bad - 1], k=3, fingerprint=FP)  # was a shape error from the mixture
    assert sorted(i for i, _ in ws.neighbors) == [good1, good2]
    assert any(i == bad and "architecture" in why for i, why in ws.skipped)
    edit_row(store, bad, quarantined_at=None, quarantine_reason=None)
    assert sorted(p.kind for p in store.verify().problems) == ["bad_file", "orphan_file"]  # its own file lost its row


def test_a_database_server_that_never_answers_is_an_error_within_the_connect_timeout(tmp_path, monkeypatch, capsys):
    import socket
    import time

    from memory_store import db

    monkeypatch.setattr(db, "CONNECT_TIMEOUT_S", 2)
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(8)  # accepts connections (the kernel does) and never says a word
    url = f"postgresql+psycopg://user:secret-pw@127.0.0.1:{silent.getsockname()[1]}/db"
    try:
        started = time.monotonic()
        assert main(["memory", "ls", "--store", url, "--weights-dir", str(tmp_path)]) == 2
        assert time.monotonic() - started < 10
    finally:
        silent.close()
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "cannot open the store's database" in err and "secret-pw" not in err
