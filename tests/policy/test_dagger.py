"""DAgger's mechanics on a real robosuite Lift env: who acts, who labels, what is kept."""

import numpy as np
import pytest

from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.errors import ConfigError
from agentic_vla.experts import expert_for, run_expert_episode
from agentic_vla.policy.dagger import DAggerConfig, PolicyDrivenExpert, labelled_episode


@pytest.fixture(scope="module")
def lift_env():
    env = make_env("robosuite/lift", EnvConfig(max_steps=12))
    yield env
    env.close()


def test_beta_one_runs_the_expert_and_labels_equal_the_executed_actions(lift_env, policy):
    reference = run_expert_episode(lift_env, expert_for("robosuite/lift"), init_state_index=3)
    demo, _ = labelled_episode(lift_env, expert_for("robosuite/lift"), policy, 3, beta=1.0, seed=0)
    np.testing.assert_allclose(demo.actions, np.stack(reference.actions), atol=1e-6)
    assert demo.attrs["expert_steps"] == len(demo)


def test_beta_zero_executes_the_policy_and_records_the_expert(lift_env, policy):
    driver = PolicyDrivenExpert(expert_for("robosuite/lift"), policy, beta=0.0, seed=0)
    obs, _ = lift_env.reset(init_state_index=3)
    driver.reset(lift_env, obs)
    executed, labels = [], []
    for _ in range(5):
        action = driver.act(lift_env, obs)
        executed.append(action)
        labels.append(driver.label)
        obs, *_ = lift_env.step(action)
    # an untrained policy does not act like the expert, and the labels are the expert's own
    assert not np.allclose(np.stack(executed), np.stack(labels), atol=0.05)
    assert driver.expert_steps == 0
    assert np.all(np.abs(np.stack(labels)) <= 1.0)


def test_a_failed_episode_is_kept_with_its_labels(lift_env, policy):
    demo, success = labelled_episode(lift_env, expert_for("robosuite/lift"), policy, 4, beta=0.0, seed=1)
    assert not success and len(demo) == 12  # the untrained policy runs to the 12-step cap
    assert demo.attrs["source"] == "dagger" and demo.attrs["success"] is False


def test_dagger_config_validates_itself():
    assert DAggerConfig().beta_at(1) == pytest.approx(0.25)
    for bad in ({"rounds": 0}, {"beta": 1.5}, {"beta_decay": -0.1}, {"max_steps": 0}):
        with pytest.raises(ConfigError):
            DAggerConfig(**bad)


def test_sft_run_config_checks_its_dagger_fields():
    from flows.config import SFTRunConfig

    assert SFTRunConfig(tasks=["robosuite/lift"], dagger={"rounds": 1}).dagger["rounds"] == 1
    with pytest.raises(ConfigError, match="unknown DAggerConfig"):
        SFTRunConfig(tasks=["robosuite/lift"], dagger={"round": 1})


def test_a_phase_that_runs_out_of_steps_puts_the_plan_off_and_a_timed_hold_does_not():
    from agentic_vla.experts.primitives import Phase

    class Wait(Phase):
        def action(self, ctx):
            return np.zeros(7)

    class Timed(Wait):
        ends_on_time = True

    for phase, off in ((Wait("w", 2), True), (Timed("t", 2), False)):
        phase.start(None)
        assert phase.step(None) is not None and phase.step(None) is not None
        assert phase.step(None) is None and phase.timed_out is off
    zero = Wait("heading", 0)  # a zero-step phase (SetHeading, RetryIf) ends at once by design
    zero.start(None)
    assert zero.step(None) is None and not zero.timed_out


def test_labels_stop_where_the_expert_went_off_its_plan(policy):
    """The untrained policy never reaches Lift's hover point, so the hover phase runs out of steps
    and the plan moves on as if it had arrived: the labels from there are not kept."""
    env = make_env("robosuite/lift", EnvConfig(max_steps=120))
    try:
        alone = expert_for("robosuite/lift")
        reference = run_expert_episode(env, alone, init_state_index=3)
        assert reference.success and not alone.off_plan  # the expert alone follows its plan
        demo, success = labelled_episode(env, expert_for("robosuite/lift"), policy, 4, beta=0.0, seed=1)
    finally:
        env.close()
    assert not success and demo.attrs["executed_steps"] == 120
    assert len(demo) <= 81  # the hover phase's 80 steps, then the first step of the next phase is cut
    assert len(demo.states) == len(demo.actions) == len(demo.obs["proprio"])


def test_stop_off_plan_false_keeps_every_step(policy):
    env = make_env("robosuite/lift", EnvConfig(max_steps=120))
    try:
        demo, _ = labelled_episode(env, expert_for("robosuite/lift"), policy, 4, beta=0.0, seed=1, stop_off_plan=False)
    finally:
        env.close()
    assert len(demo) == 120
    with pytest.raises(ConfigError, match="stop_off_plan"):
        DAggerConfig(stop_off_plan="yes")


def test_fresh_dagger_rounds_start_where_no_demo_evaluation_or_other_round_does():
    from agentic_vla.data.demo import Demo
    from tasks.collect import candidate_init_states
    from tasks.evaluate import evaluation_init_states
    from tasks.sft import dagger_jobs

    def demo(task, state, source="scripted_expert"):
        return Demo(task, "x", np.zeros((1, 7)), {"proprio": np.zeros((1, 9))},
                    attrs={"init_state_index": state, "source": source})

    demos = [demo("robosuite/lift", 1_000_000 + i) for i in range(3)] + [demo("robosuite/stack", 1_000_001),
                                                                        demo("robosuite/lift", 7, source="dagger")]
    assert dagger_jobs(demos, DAggerConfig(), 0) == [(d.task_name, d.attrs["init_state_index"]) for d in demos[:4]]
    fresh = DAggerConfig(start_states="fresh", episodes_per_state=2)
    rounds = [dagger_jobs(demos, fresh, r) for r in range(2)]
    assert [sum(t == "robosuite/lift" for t, _ in jobs) for jobs in rounds] == [6, 6]
    used = set(candidate_init_states("robosuite/lift", 1000)) | set(evaluation_init_states("robosuite/lift", 1000))
    per_round = [{s for _, s in jobs} for jobs in rounds]
    assert not per_round[0] & per_round[1] and not (per_round[0] | per_round[1]) & used
    with pytest.raises(ConfigError, match="start_states must be one of"):
        DAggerConfig(start_states="new")
