"""The warm start's weighted mixture of k state dicts, with the files' integrity check in the same pass.

``theta = sum_j w_j theta_j`` is computed over *runs*: consecutive tensors (in file order) of one
floating dtype that lie back to back in every input file, mixed as one flat array in steps of
``BLOCK_BYTES`` of each input. In each step the block of every input is first hashed (XXH3-128,
feeding the file's running digest in file order) and then mixed while it is still in the CPU
cache, so the weights files are read from memory once, and a model of many small tensors costs a
few Python calls per megabyte rather than a few per tensor.

With nothing to hash (every file known intact) over files its caller keeps mapped, the plan of a
mixture (its runs, the inputs' block views, where each tensor lands) is taken from the caller's
cache (``plans``), so a later read costs a few Python calls per block and one view per tensor.

The output of one call is one buffer allocated by numpy (which asks the kernel for huge pages for
it), laid out like the nearest entry's file; the returned tensors are views of it. Fresh memory
must be faulted in and zeroed by the kernel: in 4 KiB pages (torch's allocator, or numpy below
4 MiB per tensor) that alone cost more than the mixing, in 2 MiB pages a fraction of it.

The mixture of float32 (and float64) tensors is a chain of ``lerp``: with W_j = w_1 + ... + w_j,
``m_1 = theta_1`` and ``m_j = lerp(m_{j-1}, theta_j, w_j / W_j) = sum_{i<=j} (w_i / W_j) theta_i``,
so ``m_k`` is the mixture (the weights sum to 1) in k - 1 passes over the output instead of k.
Other float dtypes are accumulated in float32 and rounded once; integer and boolean tensors are
taken from the first (nearest) entry.

Everything runs in the calling thread unless ``MIXING_THREAD_FROM`` is set: then, from that many
bytes of output, the calling thread hashes block i + 1 while a second thread mixes block i (the
XXH3 binding holds the GIL while it hashes, torch releases it in its kernels, so the two can
overlap on two free cores). Either way nothing is returned before every digest is compared.
results/memory/memory_bench.md measures both; the default is the one that was faster there.
"""

from __future__ import annotations

import os
import queue
import threading
import warnings
from dataclasses import dataclass
from functools import partial
from typing import Sequence

import numpy as np
import torch
import xxhash

from memory_store.blobs import MappedWeights, WeightsReader, _itemsize

BLOCK_BYTES = 1 << 20  # of each input per step: k such blocks and the output's stay in the cache between hashing and mixing
# Output bytes from which a second thread mixes while this one hashes; None: never. Off by default:
# on the shared 2-core machine of results/memory/ the thread handoffs cost more than the overlap won.
MIXING_THREAD_FROM: int | None = None
_CPUS = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
_LEAD = 2  # blocks the hashing thread may run ahead of the mixing one: they stay in the shared cache


@dataclass
class _Run:
    """Tensors ``names`` of one dtype, back to back in every input and in the output."""
    dtype: torch.dtype
    names: list
    out_start: int  # byte offset in the output buffer
    numel: int
    sources: list  # per reader: (mapped file, byte offset of the run in it) or a 1-D tensor (a copy)
    file_start: int  # byte offset of the run in the first reader's file (what is hashed)
    numels: list = None  # of the tensors ``names``
    blocks: list = None  # (first element, end element, the inputs' 1-D views of those elements) per block


@dataclass
class _Plan:
    """How to mix a set of files: their runs, the output's size, and where each tensor lands in it."""
    runs: list
    total: int
    tensors: list  # per name of readers[0], in its order: (name, run index or None when empty, piece index, shape, dtype)


def neighbour_weights(cosines: Sequence[float], tau: float) -> np.ndarray:
    """w_j = softmax_j(cos(e, e_j) / tau) over the k neighbours N_k(e) of the query embedding e
    (the paper's tau 0.1), computed with the largest logit subtracted so that exp cannot overflow."""
    logits = [float(c) / float(tau) for c in cosines]  # the float64 operations numpy would do, without its calls
    top = max(logits)
    weights = np.exp(np.array([logit - top for logit in logits], dtype=np.float64))
    return weights / weights.sum()


def mix_verified(readers: list[WeightsReader], weights: np.ndarray, checks: list[str | None],
                 plans: dict | None = None) -> tuple[dict[str, torch.Tensor], list[int]]:
    """(the mixture of the readers' state dicts by ``weights``, the positions whose file failed its check).

    ``checks[j]`` is the XXH3-128 hex digest reader j's own file must have, hashed during the
    mixture; None where that file was verified already. A reader with a check must have the layout
    of ``readers[0]`` (``WeightsReader.same_layout``), because the blocks are visited in the order
    of ``readers[0]``'s file. When a position is returned the mixture must be thrown away.

    ``plans``: a cache of the plans of mixtures with nothing to hash, by the readers' mapped files;
    the caller keeps those files mapped and unchanged while their plans are in it, and empties it
    before it closes one (a plan views the maps).
    """
    first = readers[0]
    hashed = [j for j, check in enumerate(checks) if check is not None]
    hashers = {j: xxhash.xxh3_128() for j in hashed}
    for j in hashed:
        hashers[j].update(readers[j].own.view[: readers[j].own.data_start])
    ratios, cumulative = [], 0.0
    for weight in np.asarray(weights, dtype=np.float64).tolist():  # w_j / W_j, W_j summed in order as a cumsum does
        cumulative += weight
        ratios.append(weight / cumulative)
    key = tuple((id(reader.own), id(reader.base)) for reader in readers) if plans is not None and not hashed else None
    plan = plans.pop(key, None) if key is not None else None
    if plan is None:
        if hashed:  # file order, so that each file's digest is fed front to back
            names = sorted(first.names, key=lambda n: first.own.specs[n].start)
        else:
            names = list(first.names)
        with warnings.catch_warnings():  # the mapped buffers are read-only on purpose
            warnings.simplefilter("ignore", UserWarning)
            plan = _plan(readers, names)
    if key is not None:
        plans[key] = plan  # the most recently used last
        while len(plans) > _PLANS:
            plans.pop(next(iter(plans)))
    runs = plan.runs
    out = torch.from_numpy(np.empty(plan.total, dtype=np.uint8))
    steps = (step for run in runs for step in _steps(run, out, ratios))
    mixed = _tensors(plan, out)  # before the pass, which leaves the caches cold for such small work
    views = {j: readers[j].own.view for j in hashed}
    overlap = hashed and MIXING_THREAD_FROM is not None and plan.total >= MIXING_THREAD_FROM and _CPUS >= 2
    (_run_overlapped if overlap else _run_serial)(steps, hashers, views)
    hashed_to = runs[-1].file_start + runs[-1].numel * _itemsize(runs[-1].dtype) if hashed and runs else first.own.data_start
    for j in hashed:  # bytes after the last run (none in a valid file: parsing refuses gaps)
        hashers[j].update(readers[j].own.view[hashed_to:])
    digests = {j: hashers[j].hexdigest() for j in hashed}
    failed = [j for j in hashed if digests[j] != checks[j]]
    for j in hashed:
        if j not in failed:
            readers[j].own.verified(checks[j])
    return mixed, failed


_PLANS = 8  # plans a cache keeps


def _tensors(plan: _Plan, out: torch.Tensor) -> dict[str, torch.Tensor]:
    """The mixed tensors of ``plan``, as views of its output ``out``, in the order of readers[0]."""
    pieces = [(out.view(run.dtype),) if len(plan.runs) == 1 and len(run.numels) == 1 and run.numel * _itemsize(run.dtype) == plan.total
              else out[run.out_start : run.out_start + run.numel * _itemsize(run.dtype)].view(run.dtype).split_with_sizes(run.numels)
              for run in plan.runs]
    return {name: torch.empty(shape, dtype=dtype) if run is None
            else (pieces[run][piece] if len(shape) == 1 else pieces[run][piece].view(shape))
            for name, run, piece, shape, dtype in plan.tensors}


def _plan(readers: list[WeightsReader], names: list[str]) -> _Plan:
    """The runs of ``names`` (in that order) with their inputs' views, the output's size in bytes,
    and where each tensor lands in it."""
    runs: list[_Run] = []
    placed: dict[str, tuple] = {}
    position = 0
    previous_ends: list | None = None  # per reader: (mapped file, end byte) of the last tensor placed
    for name in names:
        spec0 = readers[0].spec(name)[1]
        dtype, itemsize = spec0.dtype, _itemsize(spec0.dtype)
        numel = (spec0.end - spec0.start) // itemsize
        if numel == 0:
            placed[name] = (name, None, None, spec0.shape, dtype)
            continue
        located = [reader.spec(name) for reader in readers]
        aligned = all(spec.start % itemsize == 0 for _, spec in located)
        run = runs[-1] if runs else None
        if (run is not None and aligned and run.dtype == dtype and dtype.is_floating_point and previous_ends is not None
                and not any(isinstance(source, torch.Tensor) for source in run.sources)
                and all(mapped is end_map and spec.start == end for (mapped, spec), (end_map, end) in zip(located, previous_ends))):
            run.names.append(name)
            run.numels.append(numel)
            run.numel += numel
        else:
            position = -(-position // itemsize) * itemsize  # natural alignment for the dtype
            sources = [(mapped, spec.start) if aligned else reader.flat(name) for reader, (mapped, spec) in zip(readers, located)]
            runs.append(_Run(dtype, [name], position, numel, sources, spec0.start, [numel]))
        placed[name] = (name, len(runs) - 1, len(runs[-1].names) - 1, spec0.shape, dtype)
        position += numel * itemsize
        previous_ends = [(mapped, spec.end) for mapped, spec in located] if aligned else None
    for run in runs:
        flats = [_source(source, run.dtype, run.numel) for source in run.sources]
        block = max(1, BLOCK_BYTES // _itemsize(run.dtype))
        if run.numel <= block:  # one block: no slicing at all
            run.blocks = [(0, run.numel, flats)]
        else:
            run.blocks = [(start, min(run.numel, start + block), [flat[start : start + block] for flat in flats])
                          for start in range(0, run.numel, block)]
    return _Plan(runs, position, [placed[name] for name in readers[0].names])


def _source(source, dtype: torch.dtype, numel: int) -> torch.Tensor:
    if isinstance(source, torch.Tensor):
        return source
    mapped, offset = source
    mapped: MappedWeights
    return torch.frombuffer(mapped._map, dtype=dtype, count=numel, offset=offset)


def _steps(run: _Run, out_bytes: torch.Tensor, ratios: list[float]):
    """Per block of ``run``: (its byte range in the first file, a function mixing it into the output).
    ``ratios[j]`` is w_j / W_j of the lerp chain."""
    dtype, numel = run.dtype, run.numel
    itemsize = _itemsize(dtype)
    out = out_bytes[run.out_start : run.out_start + numel * itemsize].view(dtype)
    floating = dtype.is_floating_point
    native = dtype in (torch.float32, torch.float64)
    inputs = len(run.sources)
    block = run.blocks[0][1]
    scratch = torch.empty(block, dtype=torch.float32) if floating and not native and inputs > 1 else None
    whole = len(run.blocks) == 1

    def mix(o: torch.Tensor, blocks: list[torch.Tensor]) -> None:
        if not floating or len(blocks) == 1:
            o.copy_(blocks[0])
        elif native:
            torch.lerp(blocks[0], blocks[1], ratios[1], out=o)
            for j in range(2, len(blocks)):
                o.lerp_(blocks[j], ratios[j])
        else:
            acc = scratch[: o.numel()]
            acc.copy_(blocks[0])
            for j in range(1, len(blocks)):
                acc.lerp_(blocks[j].float(), ratios[j])
            o.copy_(acc)

    file_start = run.file_start
    for start, stop, blocks in run.blocks:
        o = out if whole else out[start:stop]
        yield file_start + start * itemsize, file_start + stop * itemsize, partial(mix, o, blocks)


def _run_serial(steps, hashers: dict, views: dict) -> None:
    for begin, end, mix in steps:
        for j, hasher in hashers.items():
            hasher.update(views[j][begin:end])
        mix()


def _run_overlapped(steps, hashers: dict, views: dict) -> None:
    """Hash in this thread (the XXH3 binding holds the GIL) while a second thread mixes the blocks
    hashed just before (torch releases the GIL in its kernels). This thread blocks when it is
    ``_LEAD`` blocks ahead, which hands the GIL over at once instead of after a switch interval."""
    work: queue.SimpleQueue = queue.SimpleQueue()
    lead = threading.Semaphore(_LEAD)
    failure: list[BaseException] = []

    def mixer() -> None:
        try:
            while (mix := work.get()) is not None:
                mix()
                lead.release()
        except BaseException as exc:  # re-raised in the calling thread
            failure.append(exc)

    thread = threading.Thread(target=mixer, name="memory-store-mix", daemon=True)
    thread.start()
    try:
        for begin, end, mix in steps:
            for j, hasher in hashers.items():
                hasher.update(views[j][begin:end])
            while not lead.acquire(timeout=0.05):
                if not thread.is_alive():
                    break
            if failure:
                break
            work.put(mix)
    finally:
        work.put(None)
        thread.join()
    if failure:
        raise failure[0]
