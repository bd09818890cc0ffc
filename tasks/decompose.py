"""Stage: decompose an instruction into sub-goals (Adaptive Reward Synthesis, step 1).

The sub-goals are shown in the Prefect UI as a table, with the backend that actually produced them
(an LLM backend that fell back to the rule-based parser says so).
"""

from __future__ import annotations

from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.decomposers import Decomposer, DecomposerConfig, make_decomposer
from agentic_vla.envs import validate_instruction
from agentic_vla.subgoals import SubGoal
from tasks.artifacts import publish_table


def decompose_instruction(instruction: str, config: DecomposerConfig | Decomposer | None = None) -> list[SubGoal]:
    """Sub-goals of ``instruction``. Pass a built decomposer instead of a config to read its
    ``last_source`` afterwards."""
    decomposer = config if isinstance(config, Decomposer) else make_decomposer(config)
    return decomposer.decompose(validate_instruction(instruction))


def subgoal_rows(subgoals: list[SubGoal]) -> list[dict]:
    return [{"step": k + 1, **s.to_dict()} for k, s in enumerate(subgoals)]


@task(name="decompose", cache_policy=NO_CACHE, task_run_name="decompose {instruction}")
def decompose_task(instruction: str, config: DecomposerConfig | None = None) -> list[SubGoal]:
    decomposer = make_decomposer(config)
    subgoals = decompose_instruction(instruction, decomposer)
    publish_table(subgoal_rows(subgoals), key=f"subgoals-{instruction}",
                  description=f"Sub-goals of '{instruction}' (from the {decomposer.last_source} decomposer)")
    return subgoals
