"""Experience Memory: a durable bank of adapted policy weights, retrieved by task embedding.

Tensors in, tensors out: this package knows nothing of policies, tasks or flows.

    from memory_store import MemoryStore, EntryMetadata
    store = MemoryStore("runs/memory")
    eid = store.insert("put the bowl on the plate", embedding, policy.state_dict(),
                       EntryMetadata(success_rate=0.9, iterations=700, complexity=2))
    ws = store.warm_start(embedding, k=3, tau=0.1, fingerprint=policy.state_dict())
    if ws:
        policy.load_state_dict(ws.state_dict)
"""

from memory_store.blobs import fingerprint
from memory_store.errors import (
    CorruptEntryError,
    DatabaseBusyError,
    EntryNotFoundError,
    FingerprintMismatchError,
    InvalidInputError,
    MemoryStoreError,
    SchemaError,
    StoreNotFoundError,
)
from memory_store.records import Entry, EntryMetadata, Hit, Problem, PrunePlan, VerifyReport, WarmStart, WeightsRef
from memory_store.store import MemoryStore

__all__ = [
    "CorruptEntryError", "DatabaseBusyError", "Entry", "EntryMetadata", "EntryNotFoundError",
    "FingerprintMismatchError", "Hit", "InvalidInputError", "MemoryStore", "MemoryStoreError", "Problem",
    "PrunePlan", "SchemaError", "StoreNotFoundError", "VerifyReport", "WarmStart", "WeightsRef", "fingerprint",
]
