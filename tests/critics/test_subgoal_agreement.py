"""The state critic's sub-goals agree with each task's own success check, on real expert episodes.

One scripted-expert episode per task, a few tasks of every suite, judged as
``ops/bench/subgoal_agreement.py`` judges the whole registry: at the step the environment first
reports success, every sub-goal of the rule decomposition is achieved by its scorer alone (a final
one, such as Lift's "lift the cube", at that very step), none more than one check interval before
its physical event, and ARS's rule on the monitor's trace counts each one.
"""

import pytest

from agentic_vla.critics import StateProgressCritic
from agentic_vla.decomposers import RuleBasedDecomposer
from agentic_vla.envs import make_env
from agentic_vla.experts import expert_for
from ops.bench.subgoal_agreement import run_episode

TASKS = [
    "robosuite/lift",  # success at ~0.02 m of rise: "lift the cube" must be achieved there
    "robosuite/door",
    "libero_spatial/0",
    "libero_object/0",
    "libero_goal/0",  # open a drawer: reach its handle, LIBERO's `open` predicate
    "libero_goal/7",  # turn on the stove: LIBERO's `turnon`
    "libero_10/2",  # turn on the stove, then put the moka pot on it
]


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_every_subgoal_is_achieved_when_the_task_succeeds_and_not_before_its_event(task):
    env = make_env(task)
    try:
        subgoals = RuleBasedDecomposer().decompose(env.task.instruction)
        critic = StateProgressCritic(use_text_encoder=False)
        outcome = run_episode(env, expert_for(task), critic, subgoals, init_state=0)
    finally:
        env.close()
    assert outcome.success, f"the {task} expert failed from initial state 0"
    for o in outcome.subgoals:
        where = (f"{task}, {o.text!r}: achieved at step {o.achieved_step}, event at {o.event_step}, "
                 f"success at {outcome.success_step}, progress there {o.at_success}")
        assert o.scorer_achieved, "not achieved by its scorer when the task succeeded: " + where
        assert not o.premature, "achieved long before its physical event: " + where
        assert o.ars_achieved, "not counted by ARS: " + where
