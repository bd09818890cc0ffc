"""Flow ``demo``: the README's main job on the embedded default.

Collect scripted-expert demos, pre-train the small VLA on them, and evaluate it on its training
tasks from fixed initial states, everything recorded in the local Prefect server. Sized to finish
in minutes on a 2-core CPU machine; the numbers it prints are the embedded stand-in's, not the
paper's OpenVLA-OFT.
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from agentic_vla.policy.training import TrainConfig
from flows.config import EvalRunConfig, SFTRunConfig
from flows.evaluate import evaluate_flow
from flows.sft import sft_flow

DEMO_TASKS = ["libero_object/0", "robosuite/lift"]


@flow(name="demo", log_prints=True)
def demo_flow(run_dir: str, tasks: list[str] = DEMO_TASKS, demos_per_task: int = 20, sft_steps: int = 1500,
              eval_episodes: int = 20, workers: int = 2) -> dict:
    sft = sft_flow(SFTRunConfig(tasks=tasks, demos_per_task=demos_per_task, seeds=[0],
                                run_dir=str(Path(run_dir) / "sft"), train=TrainConfig(steps=sft_steps)))
    evaluation = evaluate_flow(EvalRunConfig(checkpoints=sft["checkpoints"], tasks=tasks, episodes=eval_episodes,
                                             workers=workers, run_dir=str(Path(run_dir) / "eval")))
    return {"sft": sft, "evaluation": evaluation}
