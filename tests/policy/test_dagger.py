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
