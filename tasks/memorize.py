"""Stage: memory insertion, the last step of Algorithm 1: store the adapted policy for later tasks.

An adapted policy is stored with its instruction's embedding (the key later warm starts retrieve
by) and its metadata only when its evaluated success rate is at least ``threshold``
(``AdaptRunConfig.insert_threshold``, 0.1 by default: one evaluation episode in ten). A policy
below that carries no evidence of having learnt the task, and mixed into the warm start of a
similar task it would only dilute better neighbours.

The tags also carry the policy's weights interface (``agentic_vla.policy.protocol.weights_interface``)
when it is not the default one, so that retrieval never mixes weights that mean different things.

A run started again after it finished finds its own entry (same run folder and iteration count in
the tags) and returns that one instead of storing a duplicate.
"""

from __future__ import annotations

from dataclasses import dataclass

from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.policy.protocol import INTERFACE_TAG, weights_interface
from memory_store import EntryMetadata, MemoryStore
from tasks.artifacts import publish_markdown
from tasks.retrieve import instruction_embedding


@dataclass
class Insertion:
    entry_id: int | None  # None: nothing stored, see ``reason``
    reason: str


def memorize_policy(policy, instruction: str, memory: str, success_rate: float, iterations: int,
                    complexity: int, tags: dict, threshold: float = 0.1) -> Insertion:
    """Insert ``policy`` into the store at ``memory`` if ``success_rate >= threshold``.

    ``complexity`` is the task's number of sub-goals; ``tags`` name where the weights come from
    (task, reward kind, base checkpoint, run folder)."""
    if success_rate < threshold:
        return Insertion(None, f"success rate {success_rate:.2f} is below the insertion threshold {threshold:.2f}")
    if (interface := weights_interface(policy)) is not None:
        tags = {**tags, INTERFACE_TAG: interface}
    metadata = EntryMetadata(success_rate=success_rate, iterations=iterations, complexity=complexity, tags=tags)
    with MemoryStore(memory) as store:
        for entry in store.query(text=instruction):
            if entry.metadata.tags == tags and entry.metadata.iterations == iterations:
                return Insertion(entry.id, f"already stored by this run as entry {entry.id}")
        entry_id = store.insert(instruction, instruction_embedding(policy, instruction), policy.state_dict(),
                                metadata, encoder=policy.config.text_encoder)
    return Insertion(entry_id, f"stored as entry {entry_id} (success rate {success_rate:.2f} >= {threshold:.2f})")


@task(name="memorize", cache_policy=NO_CACHE, task_run_name="memorize {instruction}")
def memorize_policy_task(policy, instruction: str, memory: str, success_rate: float, iterations: int,
                         complexity: int, tags: dict, threshold: float = 0.1) -> Insertion:
    insertion = memorize_policy(policy, instruction, memory, success_rate, iterations, complexity, tags, threshold)
    publish_markdown(f"**{instruction}**: {insertion.reason}.\n\nStore: `{memory}`", "memory-insertion",
                     "Experience Memory insertion")
    return insertion
