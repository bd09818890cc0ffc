"""Stage: warm-start retrieval from the Experience Memory (the first step of Algorithm 1's loop).

The task instruction is embedded with the policy's own text encoder, and the initial weights are
a soft mixture of the k nearest stored policies of the same architecture (the equation lives in
``memory_store.MemoryStore.warm_start``):

    theta_init = sum_{j in N_k(e)} softmax_j(cos(e, e_j) / tau) * theta_j

An empty store, or one without an entry of this policy's architecture, is a cold start: the
policy keeps its base weights. Entries whose weights interface differs from the policy's
(``agentic_vla.policy.protocol.weights_interface``, stored in their tags: e.g. action bins fitted to
other demos) do not count as its architecture. The ``random`` retrieval is the paper's control for similarity:
k entries of the right architecture drawn at random (seeded), mixed with uniform weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.policy.protocol import INTERFACE_TAG, weights_interface
from agentic_vla.text_encoder import get_text_encoder
from memory_store import CorruptEntryError, Entry, MemoryStore, fingerprint
from memory_store.adapters import lora_pairs, mix_adapters_exact
from tasks.artifacts import publish_markdown, publish_table


@dataclass
class Neighbour:
    id: int
    instruction: str
    cosine: float  # between the new task's embedding and the entry's
    weight: float  # the entry's share of the mixed weights


@dataclass
class Retrieval:
    mode: str  # "similarity" | "random"
    neighbours: list[Neighbour] = field(default_factory=list)
    cold_start_reason: str | None = None  # why the policy kept its base weights; None: warm-started

    @property
    def warm(self) -> bool:
        return self.cold_start_reason is None

    def to_dict(self) -> dict:
        return asdict(self)


def instruction_embedding(policy, instruction: str) -> np.ndarray:
    """The instruction's unit-norm embedding by the text encoder the policy was trained with."""
    return get_text_encoder(policy.config.text_encoder).encode([instruction])[0]


def interface_tags(policy) -> dict:
    """The tag an entry must hold to be mixed into ``policy`` (its absence reads as the default interface)."""
    return {INTERFACE_TAG: weights_interface(policy)}


def _cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)))


def _random_mixture(store: MemoryStore, policy, k: int, seed: int) -> tuple[list[Entry], list[float], dict | None]:
    """(entries, weights, state dict) for k random entries of the policy's architecture, mixed with
    uniform weights (state dict None when there is none). Integer buffers cannot be averaged and
    come from the first entry drawn."""
    candidates = store.query(fingerprint=fingerprint(policy.state_dict()), tags=interface_tags(policy))
    if not candidates:
        return [], [], None
    rng = np.random.default_rng(seed)
    drawn = [int(i) for i in rng.choice(len(candidates), size=min(k, len(candidates)), replace=False)]
    # An entry whose weights fail their check is quarantined by the store and replaced by the next
    # of the others in a seeded order, so a healthy store draws exactly what it always drew.
    spare = [int(i) for i in rng.permutation(len(candidates)) if int(i) not in drawn]
    entries, states = [], []
    for index in drawn + spare:
        if len(entries) == len(drawn):
            break
        try:
            states.append(store.load_state_dict(candidates[index].id))
        except CorruptEntryError:
            continue
        entries.append(candidates[index])
    if not entries:
        return [], [], None
    weights = [1.0 / len(entries)] * len(entries)
    if lora_pairs(states[0]) is not None:  # adapters mix as their deltas B A, as the similarity warm start does
        return entries, weights, mix_adapters_exact(states, weights)
    mixed = {name: (torch.stack([s[name].float() for s in states]).mean(0).to(tensor.dtype)
                    if tensor.is_floating_point() else tensor.clone())
             for name, tensor in states[0].items()}
    return entries, weights, mixed


def retrieve_warm_start(policy, instruction: str, memory: str, k: int = 3, tau: float = 0.1,
                        mode: str = "similarity", seed: int = 0) -> Retrieval:
    """Load the warm-start weights for ``instruction`` into ``policy`` (in place) and say where
    they came from; on a cold start the policy is left untouched."""
    embedding = instruction_embedding(policy, instruction)
    with MemoryStore(memory) as store:
        size = len(store)
        if size == 0:
            return Retrieval(mode, cold_start_reason=f"the memory at {memory} is empty")
        if mode == "random":
            entries, weights, state_dict = _random_mixture(store, policy, k, seed)
        else:
            ws = store.warm_start(embedding, k=k, tau=tau, fingerprint=policy.state_dict(), tags=interface_tags(policy))
            entries = [store.get(entry_id) for entry_id, _ in ws.neighbors]
            weights, state_dict = [w for _, w in ws.neighbors], ws.state_dict
    if state_dict is None:
        return Retrieval(mode, cold_start_reason=f"none of the {size} entries has this policy's architecture "
                                                 "and weights interface (or healthy weights)")
    policy.load_state_dict(state_dict)
    return Retrieval(mode, [Neighbour(e.id, e.instruction, _cosine(embedding, e.embedding), float(w))
                            for e, w in zip(entries, weights)])


@task(name="retrieve", cache_policy=NO_CACHE, task_run_name="warm start ({mode})")
def retrieve_warm_start_task(policy, instruction: str, memory: str, k: int = 3, tau: float = 0.1,
                             mode: str = "similarity", seed: int = 0) -> Retrieval:
    retrieval = retrieve_warm_start(policy, instruction, memory, k, tau, mode, seed)
    if retrieval.warm:
        publish_table([{"entry": n.id, "instruction": n.instruction, "cosine": round(n.cosine, 4),
                        "weight": round(n.weight, 4)} for n in retrieval.neighbours],
                      "retrieved-neighbours", f"{mode} retrieval for '{instruction}': neighbours and mixing weights")
    else:
        publish_markdown(f"Cold start: {retrieval.cold_start_reason}; the policy keeps its base weights.",
                         "retrieved-neighbours", f"{mode} retrieval for '{instruction}'")
    return retrieval
