"""The warm start's weighted mixture of k state dicts, with the files' integrity check in the same pass.

``theta = sum_j w_j theta_j`` is computed over *runs*: consecutive tensors (in file order) of one
floating dtype that lie back to back in every input file, mixed as one flat array in steps of
``BLOCK_BYTES`` of each input. In each step the block of every input is first hashed (XXH3-128,
feeding the file's running digest in file order) and then mixed while it is still in the CPU
cache, so the weights files are read from memory once, and a model of many small tensors costs a
few Python calls per megabyte rather than a few per tensor.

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


def neighbour_weights(cosines: Sequence[float], tau: float) -> np.ndarray:
    """w_j = softmax_j(cos(e, e_j) / tau) over the k neighbours N_k(e) of the query embedding e
    (the paper's tau 0.1), computed with the largest logit subtracted so that exp cannot overflow."""
    logits = np.asarray(cosines, dtype=np.float64) / tau
    weights = np.exp(logits - logits.max())
    return weights / weights.sum()


def mix_verified(readers: list[WeightsReader], weights: np.ndarray,
                 checks: list[str | None]) -> tuple[dict[str, torch.Tensor], list[int]]:
    """(the mixture of the readers' state dicts by ``weights``, the positions whose file failed its check).

    ``checks[j]`` is the XXH3-128 hex digest reader j's own file must have, hashed during the
    mixture; None where that file was verified already. A reader with a check must have the layout
    of ``readers[0]`` (``WeightsReader.same_layout``), because the blocks are visited in the order
    of ``readers[0]``'s file. When a position is returned the mixture must be thrown away.
    """
    first = readers[0]
    hashed = [j for j, check in enumerate(checks) if check is not None]
    hashers = {j: xxhash.xxh3_128() for j in hashed}
    for j in hashed:
        hashers[j].update(readers[j].own.view[: readers[j].own.data_start])
    if hashed:  # file order, so that each file's digest is fed front to back
        names = sorted(first.names, key=lambda n: first.own.specs[n].start)
    else:
        names = list(first.names)
    cumulative = np.cumsum(weights)
    ratios = [float(weights[j] / cumulative[j]) for j in range(len(weights))]
    with warnings.catch_warnings():  # the mapped buffers are read-only on purpose
        warnings.simplefilter("ignore", UserWarning)
        runs, empty, total = _plan(readers, names)
        out = torch.from_numpy(np.empty(total, dtype=np.uint8))
        steps = (step for run in runs for step in _steps(run, readers, out, ratios))
        views = {j: readers[j].own.view for j in hashed}
        overlap = hashed and MIXING_THREAD_FROM is not None and total >= MIXING_THREAD_FROM and _CPUS >= 2
        (_run_overlapped if overlap else _run_serial)(steps, hashers, views)
        hashed_to = runs[-1].file_start + runs[-1].numel * _itemsize(runs[-1].dtype) if hashed and runs else first.own.data_start
        for j in hashed:  # bytes after the last run (none in a valid file: parsing refuses gaps)
            hashers[j].update(readers[j].own.view[hashed_to:])
        mixed = {name: out[start:start + numel * _itemsize(run.dtype)].view(run.dtype).view(first.spec(name)[1].shape)
                 for run in runs for name, start, numel in _placed(run, first)}
    mixed.update({name: torch.empty(first.spec(name)[1].shape, dtype=first.spec(name)[1].dtype) for name in empty})
    digests = {j: hashers[j].hexdigest() for j in hashed}
    failed = [j for j in hashed if digests[j] != checks[j]]
    for j in hashed:
        if j not in failed:
            readers[j].own.verified(checks[j])
    return {name: mixed[name] for name in first.names}, failed


def _plan(readers: list[WeightsReader], names: list[str]) -> tuple[list[_Run], list[str], int]:
    """(the runs in ``names`` order, the names of empty tensors, the output's size in bytes)."""
    runs: list[_Run] = []
    empty: list[str] = []
    position = 0
    previous_ends: list | None = None  # per reader: (mapped file, end byte) of the last tensor placed
    for name in names:
        spec0 = readers[0].spec(name)[1]
        dtype, itemsize = spec0.dtype, _itemsize(spec0.dtype)
        numel = (spec0.end - spec0.start) // itemsize
        if numel == 0:
            empty.append(name)
            continue
        located = [reader.spec(name) for reader in readers]
        aligned = all(spec.start % itemsize == 0 for _, spec in located)
        run = runs[-1] if runs else None
        if (run is not None and aligned and run.dtype == dtype and dtype.is_floating_point and previous_ends is not None
                and not any(isinstance(source, torch.Tensor) for source in run.sources)
                and all(mapped is end_map and spec.start == end for (mapped, spec), (end_map, end) in zip(located, previous_ends))):
            run.names.append(name)
            run.numel += numel
        else:
            position = -(-position // itemsize) * itemsize  # natural alignment for the dtype
            sources = [(mapped, spec.start) if aligned else reader.flat(name) for reader, (mapped, spec) in zip(readers, located)]
            runs.append(_Run(dtype, [name], position, numel, sources, spec0.start))
        position += numel * itemsize
        previous_ends = [(mapped, spec.end) for mapped, spec in located] if aligned else None
    return runs, empty, position


def _placed(run: _Run, first: WeightsReader):
    """(name, byte offset in the output, numel) of each tensor of ``run``."""
    start = run.out_start
    for name in run.names:
        spec = first.spec(name)[1]
        numel = (spec.end - spec.start) // _itemsize(spec.dtype)
        yield name, start, numel
        start += numel * _itemsize(spec.dtype)


def _source(source, dtype: torch.dtype, numel: int) -> torch.Tensor:
    if isinstance(source, torch.Tensor):
        return source
    mapped, offset = source
    mapped: MappedWeights
    return torch.frombuffer(mapped._map, dtype=dtype, count=numel, offset=offset)


def _steps(run: _Run, readers: list[WeightsReader], out_bytes: torch.Tensor, ratios: list[float]):
    """Per block of ``run``: (its byte range in the first file, a function mixing it into the output).
    ``ratios[j]`` is w_j / W_j of the lerp chain."""
    dtype, numel = run.dtype, run.numel
    itemsize = _itemsize(dtype)
    flats = [_source(source, dtype, numel) for source in run.sources]
    out = out_bytes[run.out_start : run.out_start + numel * itemsize].view(dtype)
    floating = dtype.is_floating_point
    native = dtype in (torch.float32, torch.float64)
    block = max(1, BLOCK_BYTES // itemsize)
    scratch = torch.empty(min(block, numel), dtype=torch.float32) if floating and not native and len(flats) > 1 else None
    whole = numel <= block  # one block: no slicing at all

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

    for start in range(0, numel, block):
        stop = min(numel, start + block)
        o = out if whole else out[start:stop]
        blocks = flats if whole else [flat[start:stop] for flat in flats]
        yield run.file_start + start * itemsize, run.file_start + stop * itemsize, partial(mix, o, blocks)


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
