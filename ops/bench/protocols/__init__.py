"""Benchmark protocols: one module per table of the paper, each a Prefect flow ``bench-<name>``.

See ``base.py`` for the shared framework and ``docs/benchmarks.md`` for how to run them.
"""
