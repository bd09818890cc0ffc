"""Table 2 (one-shot): Table 1's comparison with a single expert demo per task for SFT.

    agentic-vla bench oneshot --profile quick|paper [--seeds N]

The same suites, arms, curriculum and evaluation as ``main`` (see its docstring); only the SFT base
differs: one demo per task (the paper's one-shot setting), so the base is weak and the gain of
online adaptation is the quantity of interest (the paper states +28.5 points for the full method).
"""

from __future__ import annotations

from prefect import flow

from ops.bench.protocols import main as main_protocol
from ops.bench.protocols.base import BenchContext, write_results

DEMOS_PER_TASK = 1


def plan(profile) -> int:
    return main_protocol.plan(profile)


def markdown(payload: dict) -> str:
    return main_protocol.suite_markdown(payload, "One-shot (Table 2): success rate per suite, SFT on 1 demo per task")


@flow(name="bench-oneshot", log_prints=True, validate_parameters=False)
def oneshot_flow(ctx: BenchContext) -> dict:
    payload = main_protocol.suite_table(ctx, DEMOS_PER_TASK)
    figure = main_protocol.plot(payload, ctx.work_dir / "oneshot_success.png")
    write_results(ctx, payload, markdown(payload), {"success": figure})
    return payload


def run(ctx: BenchContext) -> dict:
    return oneshot_flow(ctx)
