r"""The Experience Memory's warm start for LoRA adapters: the exact mixture of weight deltas.

An entry of a LoRA policy holds, for every adapted linear layer, the factors A_j (r x d_in) and
B_j (d_out x r) of its weight delta Delta_j = s B_j A_j (s = alpha / r, the same for every entry
of one policy type). The paper's warm start mixes full weights,

    theta_init = theta_0 + sum_{j in N_k(e)} w_j Delta_j,   w_j = softmax_j(cos(e, e_j) / tau),

and mixing the factors one by one (sum_j w_j B_j)(sum_j w_j A_j) is not that sum. The sum is itself
a LoRA of rank k r: stack sqrt(w_j) B_j side by side and sqrt(w_j) A_j on top of each other
(``mix_adapters_exact``). ``truncate_lora`` brings it back to rank r by SVD (the best rank-r
approximation in Frobenius norm, Eckart-Young) and reports the relative error it leaves.

State dicts are recognised as adapters when every floating tensor name contains ``lora_A`` or
``lora_B`` in matching pairs (peft's naming).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

LORA_A, LORA_B = "lora_A", "lora_B"


def lora_pairs(state_dict: Mapping[str, torch.Tensor]) -> dict[str, str] | None:
    """{A name: B name} when ``state_dict`` is a LoRA adapter (every float tensor in an A/B pair),
    else None."""
    pairs: dict[str, str] = {}
    floats = {name for name, t in state_dict.items() if t.is_floating_point()}
    for name in floats:
        if LORA_A in name:
            partner = name.replace(LORA_A, LORA_B)
            if partner not in floats:
                return None
            pairs[name] = partner
        elif LORA_B in name:
            if name.replace(LORA_B, LORA_A) not in floats:
                return None
        else:
            return None
    return pairs or None


def mix_adapters_exact(states: Sequence[Mapping[str, torch.Tensor]], weights: Sequence[float]) -> dict[str, torch.Tensor]:
    r"""The exact warm start of k adapters: per layer, B = [sqrt(w_1) B_1 | ... | sqrt(w_k) B_k] and
    A = [sqrt(w_1) A_1; ...; sqrt(w_k) A_k], so that B A = sum_j w_j B_j A_j (rank k r).

    ``states[j]`` are the adapters theta_j of the k neighbours N_k(e) and ``weights[j]`` their
    w_j = softmax_j(cos(e, e_j) / tau) (non-negative; they need not sum to 1). Ranks may differ
    between entries. Computed in float32 and returned in each tensor's dtype; tensors that are
    not LoRA factors (none in peft's adapters) are mixed linearly, integer ones taken from states[0].
    """
    if not states or len(states) != len(weights):
        raise ValueError(f"mix_adapters_exact needs one weight per state dict, got {len(states)} and {len(weights)}")
    if any(w < 0 for w in weights):
        raise ValueError(f"mixing weights must be non-negative, got {list(weights)}")
    pairs = lora_pairs(states[0])
    if pairs is None:
        raise ValueError("mix_adapters_exact: the state dicts are not LoRA adapters (lora_A/lora_B pairs)")
    for j, state in enumerate(states[1:], 1):
        if set(state) != set(states[0]):
            raise ValueError(f"state dict {j} holds other tensors than state dict 0: adapters of another model")
    roots = [math.sqrt(float(w)) for w in weights]
    mixed: dict[str, torch.Tensor] = {}
    for a_name, b_name in pairs.items():
        dtype = states[0][a_name].dtype
        mixed[a_name] = torch.cat([root * s[a_name].float() for root, s in zip(roots, states)], dim=0).to(dtype)
        mixed[b_name] = torch.cat([root * s[b_name].float() for root, s in zip(roots, states)], dim=1).to(dtype)
    for name, tensor in states[0].items():
        if name in mixed or name.replace(LORA_B, LORA_A) in pairs:
            continue
        mixed[name] = (sum(float(w) * s[name].float() for w, s in zip(weights, states)).to(tensor.dtype)
                       if tensor.is_floating_point() else tensor.clone())
    return {name: mixed[name] for name in states[0]}


def lora_delta(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """B A in float32 (without peft's scale s, common to every entry of one policy)."""
    return b.float() @ a.float()


def truncate_lora(a: torch.Tensor, b: torch.Tensor, rank: int) -> tuple[torch.Tensor, torch.Tensor, float]:
    """(A', B', relative error): the best rank-``rank`` factors of B A (SVD), with
    error = ||B A - B' A'||_F / ||B A||_F (0 when B A = 0 or its rank is already <= rank).

    Works on the factors only: with B = Q_b R_b and A^T = Q_a R_a (thin QR), B A = Q_b (R_b R_a^T) Q_a^T,
    so the SVD is of an (r' x r') matrix and a 4096 x 11008 layer never becomes dense.
    """
    if rank < 1:
        raise ValueError(f"truncate_lora needs a positive rank, got {rank}")
    dtype = a.dtype
    qb, rb = torch.linalg.qr(b.float())
    qa, ra = torch.linalg.qr(a.float().T)
    u, s, vh = torch.linalg.svd(rb @ ra.T)
    keep = min(rank, s.numel())
    total = float((s**2).sum())
    error = math.sqrt(float((s[keep:] ** 2).sum()) / total) if total > 0 else 0.0
    root = s[:keep].sqrt()
    new_b = (qb @ u[:, :keep]) * root
    new_a = root.unsqueeze(1) * (vh[:keep] @ qa.T)
    if keep < rank:  # pad with zero directions so the shapes match a rank-``rank`` layer
        new_b = torch.cat([new_b, new_b.new_zeros(new_b.shape[0], rank - keep)], dim=1)
        new_a = torch.cat([new_a, new_a.new_zeros(rank - keep, new_a.shape[1])], dim=0)
    return new_a.to(dtype), new_b.to(dtype), error


def truncate_adapters(state_dict: Mapping[str, torch.Tensor], rank: int) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """Every A/B pair of ``state_dict`` whose rank exceeds ``rank`` truncated to it; (state dict,
    {A name: relative error} for the pairs that were truncated)."""
    pairs = lora_pairs(state_dict)
    if pairs is None:
        raise ValueError("truncate_adapters: not a LoRA adapter state dict")
    out = dict(state_dict)
    errors: dict[str, float] = {}
    for a_name, b_name in pairs.items():
        if state_dict[a_name].shape[0] > rank:
            out[a_name], out[b_name], errors[a_name] = truncate_lora(state_dict[a_name], state_dict[b_name], rank)
    return {name: out[name] for name in state_dict}, errors
