"""A child process for the concurrency and crash tests: opens a store and writes to it.

    python memstore_child.py TARGET [--weights-dir DIR] insert --seed S --count N   # prints the new ids
    python memstore_child.py TARGET [--weights-dir DIR] loop --seed S                # inserts until killed
    python memstore_child.py TARGET [--weights-dir DIR] delete ID
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

torch.set_num_threads(1)

from memory_store import MemoryStore  # noqa: E402  (after the thread setting)
from memstore_helpers import make_embedding, make_metadata, make_state_dict  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("target")
    parser.add_argument("--weights-dir")
    sub = parser.add_subparsers(dest="action", required=True)
    insert = sub.add_parser("insert")
    insert.add_argument("--seed", type=int, required=True)
    insert.add_argument("--count", type=int, default=1)
    sub.add_parser("loop").add_argument("--seed", type=int, required=True)
    sub.add_parser("delete").add_argument("id", type=int)
    args = parser.parse_args()

    store = MemoryStore(args.target, args.weights_dir)
    if args.action == "delete":
        store.delete(args.id)
        store.close()
        return
    rng = np.random.default_rng(args.seed)
    count = args.count if args.action == "insert" else sys.maxsize
    print("ready", flush=True)
    ids = []
    for n in range(count):
        seed = args.seed * 1000 + n
        # Every third entry (from the third on) reuses seed 0's weights: shared files get exercised too.
        weights = make_state_dict(0 if n % 3 == 2 else seed)
        ids.append(store.insert(f"child {args.seed} entry {n}", make_embedding(rng), weights, make_metadata(seed)))
    print(json.dumps(ids), flush=True)
    store.close()


if __name__ == "__main__":
    main()
    # Skip the interpreter's teardown (torch's takes seconds on a loaded machine); the store is closed.
    os._exit(0)
