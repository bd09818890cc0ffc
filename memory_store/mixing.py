"""The warm start's weighted mixture of k state dicts, with the files' integrity check in the same pass.

``theta = sum_j w_j theta_j`` is computed over *runs*: consecutive tensors (in file order) of one
floating dtype that lie back to back in every input file, mixed as one flat array in steps of
``BLOCK_BYTES`` of each input. In each step the block of every input is first hashed (XXH3-128,
feeding the file's running digest in file order) and then mixed while it is still in the CPU
cache, so the weights files are read from memory once, and a model of many small tensors costs a
few Python calls per megabyte rather than a few per tensor.

Over files its caller keeps mapped, the plan of a mixture (its runs, the inputs' block views,
where each tensor lands) is kept in the caller's cache (``plans``) once those files passed their
checks, so a later read (every file known intact: nothing hashed), the first one after a hashing
read included, costs a few Python calls per block and one view per tensor.

The output of one call is one buffer allocated by numpy (which asks the kernel for huge pages for
it), laid out like the nearest entry's file; the returned tensors are views of it (or the buffer
itself, where the output is one float32 or float64 tensor). Fresh memory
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
    # (first element, end element, the inputs' views of those elements) per block: 1-D views, or in
    # the tensor's shape where the output is that one tensor (_Plan.direct)
    blocks: list = None


@dataclass
class _Plan:
    """How to mix a set of files: their runs, the output's size, and where each tensor lands in it."""
    runs: list
    total: int
    tensors: list  # per name of readers[0], in its order: (name, run index or None when empty, piece index, shape, dtype)
    direct: tuple = None  # (numpy dtype, shape) of an output that is one float32 or float64 run (see _output)
    copies: bool = False  # whether some input is a copy (of a misaligned tensor), not a view of its map


def neighbour_weights(cosines: Sequence[float], tau: float) -> np.ndarray:
    """w_j = softmax_j(cos(e, e_j) / tau) over the k neighbours N_k(e) of the query embedding e
    (the paper's tau 0.1), computed with the largest logit subtracted so that exp cannot overflow."""
    logits = [float(c) / float(tau) for c in cosines]  # the float64 operations numpy would do, without its calls
    top = max(logits)
    weights = np.exp(np.array([logit - top for logit in logits], dtype=np.float64))
    return weights / np.add.reduce(weights)  # what weights.sum() computes, without its Python wrapper


def mix_verified(readers: list[WeightsReader], weights: np.ndarray, checks: list[str | None],
                 plans: dict | None = None) -> tuple[dict[str, torch.Tensor], list[int]]:
    """(the mixture of the readers' state dicts by ``weights``, the positions whose file failed its check).

    ``checks[j]`` is the XXH3-128 hex digest reader j's own file must have, hashed during the
    mixture; None where that file was verified already. A reader with a check must have the layout
    of ``readers[0]`` (``WeightsReader.same_layout``), because the blocks are visited in the order
    of ``readers[0]``'s file. When a position is returned the mixture must be thrown away.

    ``plans``: a cache of the plans of mixtures by the readers' mapped files, which gets the plan of
    a call whose files all passed; the caller keeps those files mapped and unchanged while their
    plans are in it, and empties it before it closes one (a plan views the maps).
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
    key = tuple([(id(reader.own), id(reader.base)) for reader in readers]) if plans is not None else None
    plan = plans.pop(key, None) if key is not None else None
    if plan is not None and hashed and plan.copies:  # copies are taken afresh for the bytes hashed now
        plan = None
    if plan is None:
        # A plain nearest file's order, in which each file's digest is fed front to back, whether
        # anything is hashed or not: the plan of a first read then serves the later ones.
        names = sorted(first.names, key=lambda n: first.own.specs[n].start) if first.base is None else list(first.names)
        with warnings.catch_warnings():  # the mapped buffers are read-only on purpose
            warnings.simplefilter("ignore", UserWarning)
            plan = _plan(readers, names)
    runs = plan.runs
    outs, mixed = _output(plan)  # before the pass, which leaves the caches cold for such small work
    if not hashed:
        if key is not None:
            _keep(plans, key, plan)
        _run_known(plan, outs, ratios)
        return mixed, []
    steps = (step for run, o in zip(runs, outs) for step in _steps(run, o, ratios))
    views = {j: readers[j].own.view for j in hashed}
    overlap = MIXING_THREAD_FROM is not None and plan.total >= MIXING_THREAD_FROM and _CPUS >= 2
    (_run_overlapped if overlap else _run_serial)(steps, hashers, views)
    hashed_to = runs[-1].file_start + runs[-1].numel * _itemsize(runs[-1].dtype) if runs else first.own.data_start
    for j in hashed:  # bytes after the last run (none in a valid file: parsing refuses gaps)
        hashers[j].update(readers[j].own.view[hashed_to:])
    digests = {j: hashers[j].hexdigest() for j in hashed}
    failed = [j for j in hashed if digests[j] != checks[j]]
    for j in hashed:
        if j not in failed:
            readers[j].own.verified(checks[j])
    # Kept over files that passed, unless it holds copies (of misaligned tensors): those were taken
    # before the bytes were hashed, so only this call's check vouches for them.
    if key is not None and not failed and not plan.copies:
        _keep(plans, key, plan)
    return mixed, failed


def _keep(plans: dict, key: tuple, plan: _Plan) -> None:
    plans[key] = plan  # the most recently used last
    while len(plans) > _PLANS:
        plans.pop(next(iter(plans)))


_PLANS = 8  # plans a cache keeps
_NUMPY_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}  # those the lerp chain mixes as they are


def _output(plan: _Plan) -> tuple[list[torch.Tensor], dict[str, torch.Tensor]]:
    """(each run's view of a new output buffer, the mixed tensors of ``plan`` as views of it in the
    order of readers[0]): the mixture writes through the first, the caller gets the second. The
    buffer of a single float32 or float64 run is allocated in its dtype, and that of a single tensor
    in its shape too (``_plan`` views its inputs so): each view not made is a torch call saved."""
    if plan.direct is not None:
        out = torch.from_numpy(np.empty(plan.direct[1], dtype=plan.direct[0]))
        if len(plan.tensors) == 1 and plan.tensors[0][3] == plan.direct[1]:
            return [out], {plan.tensors[0][0]: out}
        outs = [out]
    else:
        out = torch.from_numpy(np.empty(plan.total, dtype=np.uint8))
        outs = [out.view(run.dtype) if run.numel * _itemsize(run.dtype) == plan.total
                else out[run.out_start : run.out_start + run.numel * _itemsize(run.dtype)].view(run.dtype)
                for run in plan.runs]
    pieces = [(o,) if len(run.numels) == 1 else o.split_with_sizes(run.numels) for run, o in zip(plan.runs, outs)]
    return outs, {name: torch.empty(shape, dtype=dtype) if run is None
                  else (pieces[run][piece] if len(shape) == 1 else pieces[run][piece].view(*shape) if shape
                        else pieces[run][piece].view(()))  # unpacked: torch parses a tuple argument slower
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
    plan = _Plan(runs, position, [placed[name] for name in readers[0].names],
                 copies=any(isinstance(source, torch.Tensor) for run in runs for source in run.sources))
    direct = len(runs) == 1 and runs[0].dtype in _NUMPY_DTYPES
    for run in runs:
        flats = [_source(source, run.dtype, run.numel) for source in run.sources]
        block = max(1, BLOCK_BYTES // _itemsize(run.dtype))
        if run.numel <= block:  # one block: no slicing at all
            run.blocks = [(0, run.numel, flats)]
        else:
            run.blocks = [(start, min(run.numel, start + block), [flat[start : start + block] for flat in flats])
                          for start in range(0, run.numel, block)]
    if direct:
        shape = (runs[0].numel,)
        if len(plan.tensors) == 1 and len(runs[0].blocks) == 1:  # the output is this one tensor: mixed in its shape
            shape = plan.tensors[0][3]
            runs[0].blocks = [(0, runs[0].numel, [flat.view(shape) for flat in runs[0].blocks[0][2]])]
        plan.direct = (_NUMPY_DTYPES[runs[0].dtype], shape)
    return plan


def _source(source, dtype: torch.dtype, numel: int) -> torch.Tensor:
    if isinstance(source, torch.Tensor):
        return source
    mapped, offset = source
    mapped: MappedWeights
    return torch.frombuffer(mapped._map, dtype=dtype, count=numel, offset=offset)


def _mixer(run: _Run, ratios: list[float]):
    """The function mixing one block of ``run``'s inputs into its part ``o`` of the output.
    ``ratios[j]`` is w_j / W_j of the lerp chain."""
    dtype = run.dtype
    floating = dtype.is_floating_point
    native = dtype in (torch.float32, torch.float64)
    scratch = torch.empty(run.blocks[0][1], dtype=torch.float32) if floating and not native and len(run.sources) > 1 else None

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

    return mix


def _steps(run: _Run, out: torch.Tensor, ratios: list[float]):
    """Per block of ``run``: its byte range in the first file and a function mixing it into ``out``,
    the run's view of the output."""
    itemsize = _itemsize(run.dtype)
    mix = _mixer(run, ratios)
    whole = len(run.blocks) == 1
    file_start = run.file_start
    for start, stop, blocks in run.blocks:
        o = out if whole else out[start:stop]
        yield file_start + start * itemsize, file_start + stop * itemsize, partial(mix, o, blocks)


def _run_known(plan: _Plan, outs: list[torch.Tensor], ratios: list[float]) -> None:
    """The mixture with nothing to hash: each block straight into ``outs`` (the runs' views of the
    output), without the hashing pass's generators and per-block closures."""
    for run, out in zip(plan.runs, outs):
        mix = _mixer(run, ratios)
        if len(run.blocks) == 1:
            mix(out, run.blocks[0][2])
        else:
            for start, stop, blocks in run.blocks:
                mix(out[start:stop], blocks)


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
