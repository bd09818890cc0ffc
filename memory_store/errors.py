"""Errors raised by the memory store. Messages say what is wrong and what to change.

The package imports nothing from the rest of agentic-vla, so these do not derive from
``AgenticVLAError``; the CLI turns every ``MemoryStoreError`` into an ``error: ...`` line.
"""


class MemoryStoreError(Exception):
    """Base class of every error the memory store raises on purpose."""


class InvalidInputError(MemoryStoreError, ValueError):
    """An argument was rejected before anything was written."""


class FingerprintMismatchError(InvalidInputError):
    """A state dict's parameter names, shapes or dtypes differ from the model it must match."""


class EntryNotFoundError(MemoryStoreError, KeyError):
    def __str__(self) -> str:  # KeyError would otherwise print the message with quotes around it
        return str(self.args[0]) if self.args else ""


class CorruptEntryError(MemoryStoreError):
    """An entry's weights file is missing or its content hash does not match; the entry is quarantined."""


class StoreNotFoundError(MemoryStoreError):
    """A store that must already exist (``create=False``) does not."""


class StoreNotWritableError(MemoryStoreError):
    """A write was asked of a store opened read-only (its folder or medium cannot be written)."""


class StorageError(MemoryStoreError):
    """A file of the store could not be written (disk full, permissions); the store is unchanged."""


class SchemaError(MemoryStoreError):
    """The database schema cannot be brought to the revision this code expects."""


class DatabaseBusyError(MemoryStoreError):
    """A write kept colliding with other writers after every retry."""
