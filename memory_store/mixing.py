"""The warm start's weighted mixture of k state dicts, with the files' integrity check in the same pass.

``theta = sum_j w_j theta_j`` is computed tensor by tensor and, inside a tensor, in blocks of
``BLOCK`` elements: each block of every input is first hashed (XXH3-128, feeding the file's
running digest in file order) and then mixed while it is still in the CPU cache, so the weights
files are read from memory once. The output is allocated by numpy, which asks the kernel for huge
pages: torch's allocator faults fresh memory in 4 KiB pages, which alone cost more than the mixing.

The mixture of float32 (and float64) tensors is a chain of ``lerp``: with W_j = w_1 + ... + w_j,
``m_1 = theta_1`` and ``m_j = lerp(m_{j-1}, theta_j, w_j / W_j) = sum_{i<=j} (w_i / W_j) theta_i``,
so ``m_k`` is the mixture (the weights sum to 1) in k - 1 passes over the output instead of k.
Other float dtypes are accumulated in float32 and rounded once; integer and boolean tensors are
taken from the first (nearest) entry.
"""

from __future__ import annotations

import warnings

import numpy as np
import torch
import xxhash

from memory_store.blobs import WeightsReader

BLOCK = 1 << 18  # elements per block: 1 MiB of float32, which stays in the cache between hashing and mixing


def _empty(numel: int, dtype: torch.dtype, itemsize: int) -> torch.Tensor:
    return torch.from_numpy(np.empty(numel * itemsize, dtype=np.uint8)).view(dtype)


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
    mixed: dict[str, torch.Tensor] = {}
    with warnings.catch_warnings():  # the mapped buffers are read-only on purpose
        warnings.simplefilter("ignore", UserWarning)
        for name in names:
            flats = [reader.flat(name) for reader in readers]
            spans = {j: readers[j].own.specs[name].start for j in hashed}
            shape = readers[0].spec(name)[1].shape
            mixed[name] = _mix_tensor(flats, ratios, hashers, spans, readers).view(shape)
            del flats
    digests = {j: hashers[j].hexdigest() for j in hashed}
    failed = [j for j in hashed if digests[j] != checks[j]]
    for j in hashed:
        if j not in failed:
            readers[j].own.verified()
    return {name: mixed[name] for name in first.names}, failed


def _mix_tensor(flats: list[torch.Tensor], ratios: list[float], hashers: dict, spans: dict,
                readers: list[WeightsReader]) -> torch.Tensor:
    """The mixture of the 1-D ``flats``; ``ratios[j]`` is w_j / W_j of the lerp chain."""
    head = flats[0]
    numel, itemsize = head.numel(), head.element_size()
    out = _empty(numel, head.dtype, itemsize)
    floating = head.is_floating_point()
    native = head.dtype in (torch.float32, torch.float64)
    scratch = torch.empty(min(BLOCK, numel), dtype=torch.float32) if floating and not native else None
    whole = numel <= BLOCK  # one block: no slicing at all
    for start in range(0, numel, BLOCK) if numel else ():
        stop = min(numel, start + BLOCK)
        for j, hasher in hashers.items():
            offset = spans[j]
            hasher.update(readers[j].own.view[offset + start * itemsize : offset + stop * itemsize])
        o = out if whole else out[start:stop]
        blocks = flats if whole else [flat[start:stop] for flat in flats]
        if not floating or len(blocks) == 1:
            o.copy_(blocks[0])
        elif native:
            torch.lerp(blocks[0], blocks[1], ratios[1], out=o)
            for j in range(2, len(blocks)):
                o.lerp_(blocks[j], ratios[j])
        else:
            acc = scratch[: stop - start]
            acc.copy_(blocks[0])
            for j in range(1, len(blocks)):
                acc.lerp_(blocks[j].float(), ratios[j])
            o.copy_(acc)
    return out
