"""Experience Memory timings: retrieval against numpy brute force, inserts, warm start, prune.

    python -m ops.bench.memory_bench [--out results/memory] [--queries 200] [--workdir DIR]

Everything runs single-threaded (torch, FAISS, BLAS; the warm start's alternative with a mixing
thread aside) in one process, on stores in a temporary folder on the local disk. How entries are made, per part:

* retrieval (100 / 10k / 100k entries): one store grown by ``insert_many`` in batches, with random
  384-d embeddings and 100 distinct tiny state dicts cycled, so the 100k entries share 100
  content-addressed weights files (the index and the database hold 100k real rows);
* inserts: ``insert`` one at a time of a 0.5 MB policy with its own weights, each a full durable
  write (file fsync, commit, index file);
* warm start: k=3 entries of each model size, distinct weights, files in the page cache and older
  than the stamps' racy window, into one freshly allocated output each call. Timed three ways,
  alternating call by call so all see the same load: later reads (the files passed their check
  earlier in this process and are unchanged: nothing hashed), a process's first read (every byte
  checked against the entries' XXH3-128 values in the mixing pass, block by block: hash, then mix
  while in the cache), and the first read with a second thread mixing while the calling one hashes
  (the XXH3 binding holds the GIL, torch's kernels release it); the reference is a memory copy
  (numpy ``copyto`` of 512 MiB, best of 5) measured just before;
* prune: a fresh 10k-entry store (200 clustered tasks, random success rates) pruned to 100.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy and torch load their thread pools

import argparse
import hashlib
import tempfile
import time
from importlib import metadata
from pathlib import Path

import faiss
import numpy as np
import torch
import xxhash

from memory_store import EntryMetadata, MemoryStore, blobs, fingerprint, mixing
from memory_store.index import normalize
from ops.bench.common import BenchmarkRecord

DIM = 384
RETRIEVAL_SIZES = (100, 10_000, 100_000)
MODEL_MB = (1, 8, 64, 256)
WARM_START_SAMPLES = 15  # per mode and size: the median of 7 moved by ~20% between runs at 1 MB


def percentiles_us(samples: list[float]) -> dict:
    a = np.array(samples) * 1e6
    return {"p50_us": round(float(np.percentile(a, 50)), 1), "p99_us": round(float(np.percentile(a, 99)), 1)}


def tiny_state_dict(seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"w": torch.randn(8, 8, generator=g), "b": torch.randn(8, generator=g)}


def policy_of_mb(mb: float, seed: int) -> dict[str, torch.Tensor]:
    """Float32 square layers totalling about ``mb`` megabytes."""
    g = torch.Generator().manual_seed(seed)
    side = 512
    layers = max(1, round(mb * 1e6 / (4 * side * side)))
    if mb < 4 * side * side * 1e-6:  # smaller than one layer: one smaller layer
        side = int((mb * 1e6 / 4) ** 0.5)
        layers = 1
    return {f"layer{i}.weight": torch.randn(side, side, generator=g) for i in range(layers)}


def memcpy_gb_s() -> float:
    src = np.ones(512 * 2**20 // 8)
    dst = np.empty_like(src)
    best = min(_timed(lambda: np.copyto(dst, src)) for _ in range(5))
    return src.nbytes / best / 1e9


def sha256_gb_s() -> float:
    data = os.urandom(128 * 2**20)
    return len(data) / min(_timed(lambda: hashlib.sha256(data).digest()) for _ in range(3)) / 1e9


def xxh3_gb_s() -> float:
    data = os.urandom(128 * 2**20)
    return len(data) / min(_timed(lambda: xxhash.xxh3_128_digest(data)) for _ in range(3)) / 1e9


def _timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


class _TimedHasher:
    """XXH3-128 that adds the time of each update to ``clock[0]``."""

    def __init__(self, clock: list[float]) -> None:
        self._hasher, self._clock = xxhash.xxh3_128(), clock

    def update(self, data) -> None:
        start = time.perf_counter()
        self._hasher.update(data)
        self._clock[0] += time.perf_counter() - start

    def hexdigest(self) -> str:
        return self._hasher.hexdigest()


def hashing_share(call) -> float:
    """The share of one ``call`` (a serial warm start) spent inside its XXH3 updates, timed there:
    the updates are disjoint parts of the call, so the share cannot exceed 1."""
    clock = [0.0]
    real = mixing.xxhash
    mixing.xxhash = type("TimedXXHash", (), {"xxh3_128": staticmethod(lambda: _TimedHasher(clock))})
    try:
        total = _timed(call)
    finally:
        mixing.xxhash = real
    return clock[0] / total


def bench_retrieval(root: Path, queries: int, rng: np.random.Generator) -> tuple[dict, MemoryStore]:
    store = MemoryStore(root / "retrieval")
    weights = [tiny_state_dict(s) for s in range(100)]
    meta = EntryMetadata(success_rate=0.5, iterations=1)
    results, bulk = {}, []
    all_embeddings = np.zeros((0, DIM), dtype=np.float32)
    for size in RETRIEVAL_SIZES:
        while len(all_embeddings) < size:
            batch = min(10_000, size - len(all_embeddings))
            embeddings = rng.normal(size=(batch, DIM)).astype(np.float32)
            start = len(all_embeddings)
            items = [(f"task {start + i}", embeddings[i], weights[(start + i) % 100], meta) for i in range(batch)]
            bulk.append((batch, _timed(lambda: store.insert_many(items, encoder="random-384"))))
            all_embeddings = np.concatenate([all_embeddings, embeddings])
        unit = normalize(all_embeddings)
        qs = rng.normal(size=(queries, DIM)).astype(np.float32)
        store.retrieve(qs[0], k=3)  # loads the index once, as any process's first query does
        t_store, t_faiss, t_numpy, agree = [], [], [], 0
        for q in qs:
            start = time.perf_counter()
            hits = store.retrieve(q, k=3)
            t_store.append(time.perf_counter() - start)
            qn = normalize(q[None])
            start = time.perf_counter()
            store._index.search(qn, 3)
            t_faiss.append(time.perf_counter() - start)
            start = time.perf_counter()
            scores = unit @ qn[0]
            top = np.argpartition(-scores, 3)[:3]
            top = top[np.argsort(-scores[top])]
            t_numpy.append(time.perf_counter() - start)
            agree += [h.id for h in hits] == [int(i) + 1 for i in top]  # ids are 1.. in insertion order
        # Each method again in a loop of its own: interleaved, each one runs on the caches the one
        # before it filled (the brute force's 15 MB pass evicts the index the next retrieve scans).
        own = {name: [] for name in ("store_retrieve", "faiss_search", "numpy_brute_force")}
        for q in qs:
            start = time.perf_counter()
            store.retrieve(q, k=3)
            own["store_retrieve"].append(time.perf_counter() - start)
        for q in qs:
            qn = normalize(q[None])
            start = time.perf_counter()
            store._index.search(qn, 3)
            own["faiss_search"].append(time.perf_counter() - start)
        for q in qs:
            qn = normalize(q[None])
            start = time.perf_counter()
            scores = unit @ qn[0]
            top = np.argpartition(-scores, 3)[:3]
            top = top[np.argsort(-scores[top])]
            own["numpy_brute_force"].append(time.perf_counter() - start)
        results[str(size)] = {
            "store_retrieve": percentiles_us(t_store), "faiss_search": percentiles_us(t_faiss),
            "numpy_brute_force": percentiles_us(t_numpy), "top3_agreement": agree / queries,
            "own_loop": {name: percentiles_us(samples) for name, samples in own.items()},
        }
    rows = sum(n for n, _ in bulk)
    results["bulk_insert_many"] = {"entries": rows, "seconds": round(sum(t for _, t in bulk), 2),
                                   "entries_per_s": round(rows / sum(t for _, t in bulk), 1), "distinct_weight_files": 100}
    return results, store


def bench_inserts(root: Path, big_store: MemoryStore, rng: np.random.Generator) -> dict:
    store = MemoryStore(root / "inserts")
    count = 100
    policies = [policy_of_mb(0.5, seed) for seed in range(count)]
    mb = sum(t.numel() * 4 for t in policies[0].values()) / 1e6
    meta = EntryMetadata(success_rate=0.5, iterations=1)
    embeddings = rng.normal(size=(count, DIM)).astype(np.float32)
    elapsed = _timed(lambda: [store.insert(f"task {i}", embeddings[i], policies[i], meta) for i in range(count)])
    # Into the 100k store every insert rewrites the 150 MB index file: the cost of a persisted flat index.
    big = [_timed(lambda: big_store.insert("late task", rng.normal(size=DIM), policies[i], meta)) for i in range(5)]
    return {"fresh_store": {"inserts": count, "model_mb": round(mb, 3), "inserts_per_s": round(count / elapsed, 1),
                            "mb_per_s": round(count * mb / elapsed, 1), "mean_ms": round(1e3 * elapsed / count, 2)},
            "into_100k_store_median_ms": round(1e3 * float(np.median(big)), 1)}


def fresh_output_seconds(nbytes: int) -> float:
    """Median time to allocate ``nbytes`` as warm_start does (one numpy buffer) and touch every page:
    the kernel zeroes new memory, a cost the memory-copy reference (into a reused buffer) lacks."""
    def touch():
        np.empty(nbytes, dtype=np.uint8)[::4096] = 0
    return float(np.median([_timed(touch) for _ in range(5)]))


def bench_warm_start(root: Path, rng: np.random.Generator) -> dict:
    """Each size three ways, alternating call by call so that all see the same load:

    * ``later``: the files passed their check earlier in this process and are unchanged (their stamp,
      ``blobs.RACY_NS``): nothing is hashed, as for every warm start of a store in use but the first;
    * ``first``: a process's first read of these files (the stamps and the store's kept maps forgotten
      before each call): every file opened and mapped, every byte hashed in the mixing pass, in the
      calling thread;
    * ``first_mixing_thread``: the same with a second thread mixing while this one hashes.

    The files are written and then left older than ``RACY_NS``, as the entries of a store in use are.
    Each size is compared with the machine's memory copy measured just before its calls (the machine
    is shared, and a reference taken minutes earlier drifts with the load)."""
    results = {}
    default_from = mixing.MIXING_THREAD_FROM
    for mb in MODEL_MB:
        store = MemoryStore(root / f"warm_{mb}")
        anchor = rng.normal(size=DIM).astype(np.float32)
        policies = [policy_of_mb(mb, seed) for seed in range(3)]
        for i, policy in enumerate(policies):
            store.insert(f"task {i}", anchor + 0.1 * rng.normal(size=DIM), policy, EntryMetadata(success_rate=0.5, iterations=1))
        size_mb = sum(t.numel() * t.element_size() for t in policies[0].values()) / 1e6
        wanted = fingerprint(policies[0])
        del policies
        time.sleep(blobs.RACY_NS / 1e9 + 0.2)  # older than a stamp's racy window
        store.warm_start(anchor, k=3, fingerprint=wanted)  # page cache warm, stamps taken
        call = lambda: store.warm_start(anchor, k=3, fingerprint=wanted)  # noqa: E731
        # "later" runs right after a serial call: the call after a threaded one is slower for reasons
        # of its own (the thread's caches and pages), which a store in use does not see.
        times: dict[str, list[float]] = {"first_mixing_thread": [], "first": [], "later": []}
        memcpy = memcpy_gb_s()
        try:
            for _ in range(WARM_START_SAMPLES):
                for mode in times:
                    mixing.MIXING_THREAD_FROM = 0 if mode == "first_mixing_thread" else default_from
                    if mode != "later":
                        blobs._INTACT.clear()
                        store._forget_kept()  # a first read also opens and maps every file
                    times[mode].append(_timed(call))
            mixing.MIXING_THREAD_FROM = None  # serial: the hash updates are disjoint parts of the call
            shares = []
            for _ in range(3):
                blobs._INTACT.clear()
                store._forget_kept()
                shares.append(hashing_share(call))
        finally:
            mixing.MIXING_THREAD_FROM = default_from
        row = {"model_mb": round(size_mb, 2), "memcpy_gb_s": round(memcpy, 2), "samples": WARM_START_SAMPLES}
        for mode, samples in times.items():
            seconds = float(np.median(samples))
            rate = 3 * size_mb / seconds
            row[mode] = {"seconds": round(seconds, 4), "input_mb_per_s": round(rate, 1), "of_memcpy": round(rate / 1e3 / memcpy, 3)}
        row["first_hash_check_share"] = round(float(np.median(shares)), 3)
        row["fresh_output_share"] = round(fresh_output_seconds(int(size_mb * 1e6)) / row["later"]["seconds"], 2)
        results[f"{mb}MB"] = row
        store.close()
    return results


def bench_prune(root: Path, rng: np.random.Generator) -> dict:
    store = MemoryStore(root / "prune")
    centres = normalize(rng.normal(size=(200, DIM)))
    task = rng.integers(0, 200, size=10_000)
    embeddings = centres[task] + 0.3 / np.sqrt(DIM) * rng.normal(size=(10_000, DIM)).astype(np.float32)
    weights = [tiny_state_dict(s) for s in range(100)]
    items = [(f"task {task[i]}", embeddings[i], weights[i % 100],
              EntryMetadata(success_rate=float(rng.uniform()), iterations=1)) for i in range(10_000)]
    store.insert_many(items)
    dry = _timed(lambda: store.prune(capacity=100, dry_run=True))
    plan = None

    def run():
        nonlocal plan
        plan = store.prune(capacity=100)

    real = _timed(run)
    kept_tasks = len({int(task[i - 1]) for i in plan.kept})
    return {"entries": 10_000, "capacity": 100, "dry_run_s": round(dry, 2), "prune_s": round(real, 2),
            "distinct_tasks_kept": kept_tasks, "left": len(store)}


def markdown(r: dict) -> str:
    lines = ["Each method in a loop of its own over the same queries, p50 / p99; then the three interleaved "
             "per query, where each runs on the caches the one before it filled:", "",
             "| entries | `retrieve` k=3 | FAISS search | numpy brute force | interleaved: `retrieve` / FAISS / numpy p50 | top-3 agreement |",
             "|---:|---:|---:|---:|---:|---:|"]
    for size in RETRIEVAL_SIZES:
        x = r["retrieval"][str(size)]
        o = x["own_loop"]
        cell = lambda d: f"{d['p50_us']:.0f} / {d['p99_us']:.0f} µs"
        lines.append(f"| {size:,} | {cell(o['store_retrieve'])} | {cell(o['faiss_search'])} | {cell(o['numpy_brute_force'])} | "
                     f"{x['store_retrieve']['p50_us']:.0f} / {x['faiss_search']['p50_us']:.0f} / {x['numpy_brute_force']['p50_us']:.0f} µs | "
                     f"{x['top3_agreement']:.0%} |")
    ins = r["inserts"]["fresh_store"]
    bulk = r["retrieval"]["bulk_insert_many"]
    lines += ["", f"Inserts (durable, one at a time, {ins['model_mb']} MB policy): **{ins['inserts_per_s']}/s** "
              f"({ins['mean_ms']} ms each); into the 100k store {r['inserts']['into_100k_store_median_ms']} ms each "
              f"(the whole flat index file is rewritten). Bulk `insert_many`: {bulk['entries_per_s']:,.0f} entries/s "
              f"({bulk['entries']:,} entries sharing {bulk['distinct_weight_files']} weights files).", "",
              "| model size | later reads: `warm_start` k=3, input read and mixed, of memory copy (target ≥ 50%) | "
              "a process's first read, every byte hashed: time, of memory copy | first read with a mixing thread | "
              "first read: share in XXH3 checks (timed) | est. share of later reads: faulting in the fresh output |",
              "|---:|---:|---:|---:|---:|---:|"]
    for key, x in r["warm_start"].items():
        later, first, threaded = x["later"], x["first"], x["first_mixing_thread"]
        lines.append(f"| {x['model_mb']} MB | {1e3 * later['seconds']:.1f} ms, {later['input_mb_per_s']:,.0f} MB/s, "
                     f"**{later['of_memcpy']:.0%}** | {1e3 * first['seconds']:.1f} ms, {first['of_memcpy']:.0%} | "
                     f"{1e3 * threaded['seconds']:.1f} ms, {threaded['of_memcpy']:.0%} | "
                     f"{x['first_hash_check_share']:.0%} | {x['fresh_output_share']:.0%} |")
    p = r["prune"]
    load = r["load_average_1min"]
    ten_k = r["retrieval"]["10000"]
    lines += ["", f"Targets: `retrieve` k=3 at 10,000 entries p50 {ten_k['own_loop']['store_retrieve']['p50_us']:.0f} µs in its own "
              f"loop, {ten_k['store_retrieve']['p50_us']:.0f} µs interleaved (target < 1000 µs); `warm_start` at "
              + ", ".join(f"{x['later']['of_memcpy']:.0%}" for x in r["warm_start"].values()) + " of memory copy by model "
              "size on later reads, " + ", ".join(f"{x['first']['of_memcpy']:.0%}" for x in r["warm_start"].values())
              + " on a process's first read (target ≥ 50%)."]
    lines += ["", f"Machine memory copy: {r['memcpy_gb_s']:.1f} GB/s at the start, "
              + ", ".join(f"{x['memcpy_gb_s']:.1f}" for x in r["warm_start"].values())
              + " GB/s just before each model size's warm starts (their reference); "
              f"XXH3-128: {r['xxh3_gb_s']:.1f} GB/s; "
              f"sha256: {r['sha256_gb_s']:.2f} GB/s (same run; "
              f"load average {load['start']} → {load['end']} on {os.cpu_count()} shared cores).", "",
              f"Prune {p['entries']:,} → {p['capacity']}: {p['dry_run_s']} s scoring (dry run), {p['prune_s']} s with the deletes; "
              f"the kept entries cover {p['distinct_tasks_kept']} of 200 tasks."]
    lines += ["", "A weights file is hashed (XXH3-128) on its first read in a process; later reads of an unchanged "
              "file (same device, inode, size, modification and status-change times, older than "
              f"{blobs.RACY_NS / 1e9:g} s) skip the hash, so a store in use pays it once per file and process "
              "(docs/memory.md). The first-read columns forget the stamps and the store's kept maps before each call.",
              "", "The XXH3 share is timed inside serial warm starts: each hash update of the call is timed and "
              "their sum divided by the call's wall time (median of 3 calls), so it cannot exceed 100%. "
              "The fresh-output share is the median time to allocate a buffer of the model's "
              "size as `warm_start` does and touch every page, in the same process, over the warm start's time: "
              "new pages are zeroed by the kernel, memory the C allocator kept from an earlier free is not, so it "
              "varies with what the process freed before. `warm_start` returns new tensors, so it pays this on "
              "every call, while the memory-copy reference copies into a buffer it reuses. With a mixing thread "
              "the shares overlap and may sum past 100%.",
              "",
              "Retrieval: the interleaved loop runs first, so each of its queries fetches its hits' rows from SQLite; "
              "the loops of their own repeat the same queries, whose hits' fields `retrieve` has cached since (entries "
              "never change within a generation)."]
    return "\n".join(lines) + "\n"


def plot(r: dict, path: Path) -> None:
    from agentic_vla.plots import saved_figure

    with saved_figure(path, figsize=(5, 3.5), dpi=120) as (fig, ax):
        for key, label in (("store_retrieve", "MemoryStore.retrieve"), ("faiss_search", "FAISS search"), ("numpy_brute_force", "numpy brute force")):
            ax.plot(RETRIEVAL_SIZES, [r["retrieval"][str(n)][key]["p50_us"] for n in RETRIEVAL_SIZES], marker="o", label=label)
        ax.set(xscale="log", yscale="log", xlabel="entries", ylabel="p50 latency (µs), k=3, 1 thread")
        ax.legend()
        ax.grid(alpha=0.3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="results/memory")
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--workdir", help="folder for the temporary stores (default: the system's temp folder)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    faiss.omp_set_num_threads(1)
    record = BenchmarkRecord("memory_bench", notes=__doc__.split("\n\n", 2)[2].strip())
    record.settings = {"dim": DIM, "queries": args.queries, "k": 3, "threads": 1,
                       "extra_versions": {p: metadata.version(p) for p in ("alembic", "psycopg")}}
    # The machine is shared: the load says how much the other processes may have slowed this run.
    record.results["load_average_1min"] = {"start": round(os.getloadavg()[0], 2)}
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        root = Path(tmp)
        record.results["memcpy_gb_s"] = round(memcpy_gb_s(), 2)
        record.results["sha256_gb_s"] = round(sha256_gb_s(), 2)
        record.results["xxh3_gb_s"] = round(xxh3_gb_s(), 2)
        record.results["retrieval"], big_store = bench_retrieval(root, args.queries, rng)
        record.results["inserts"] = bench_inserts(root, big_store, rng)
        big_store.close()
        record.results["warm_start"] = bench_warm_start(root, rng)
        record.results["prune"] = bench_prune(root, rng)
    record.results["load_average_1min"]["end"] = round(os.getloadavg()[0], 2)
    out = Path(args.out)
    record.write(out / "memory_bench.json", markdown=markdown(record.results))
    plot(record.results, out / "memory_bench_retrieval.png")
    print(markdown(record.results))


if __name__ == "__main__":
    main()
