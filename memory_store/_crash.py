"""Named crash points, so that tests can kill a process at an exact step of a write.

Setting ``MEMORY_STORE_CRASH_AT=<point>`` makes the process exit immediately (``os._exit``: no
cleanup, no flush, like a SIGKILL) when it reaches that point. The crash-consistency tests use it to
check that a store killed anywhere inside an insert or a delete is repaired by ``verify(repair=True)``.
Unset (the normal case) a crash point costs one dictionary lookup.
"""

import os

CRASH_ENV = "MEMORY_STORE_CRASH_AT"
CRASH_EXIT_CODE = 86

# In the order an insert reaches them, then the one of a delete.
POINTS = (
    "weights_tmp_written",  # temporary weights file written and fsynced, not yet renamed
    "weights_renamed",  # weights file in place, directory not yet fsynced
    "row_inserted",  # row inserted, transaction not committed
    "committed",  # row committed, FAISS index not yet updated
    "index_tmp_written",  # new index written to its temporary file, not yet renamed
    "index_renamed",  # index in place, directory not yet fsynced
    "delete_unlinked",  # delete: weights file removed, row deletion not committed
)


def crash_point(name: str) -> None:
    if os.environ.get(CRASH_ENV) == name:
        os._exit(CRASH_EXIT_CODE)
