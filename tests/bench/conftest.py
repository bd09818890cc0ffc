"""Fixtures of the benchmark-suite tests: the Prefect harness and shared, throw-away bench folders."""

import pytest


@pytest.fixture(scope="session")
def bench_root(tmp_path_factory):
    """One folder for the session: a shared SFT cache and demo folder, so that every protocol's
    smoke run reuses the same tiny base policy (1 demo, 50 steps) instead of training its own."""
    return tmp_path_factory.mktemp("bench")


@pytest.fixture(scope="session")
def make_ctx(bench_root):
    from ops.bench.protocols.base import BenchContext, get_profile

    def make(protocol: str, profile: str = "smoke"):
        return BenchContext(protocol, get_profile(profile, protocol=protocol), out_dir=bench_root / "results" / protocol,
                            work_dir=bench_root / "runs" / protocol, sft_cache=bench_root / "_sft",
                            data_dir=bench_root / "demos")

    return make
