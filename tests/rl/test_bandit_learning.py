"""End to end: a few GRPO iterations on a one-step contextual bandit make the sampled policy
succeed far more often. Rollouts are the policy's own ``act``; rewards, groups, the success-rate
filter, advantages, the clipped loss and the optimizer steps are the project's
(``agentic_vla.rl.update.grpo_update``); only the environment is built here."""

import numpy as np
import torch

from agentic_vla.rl.update import GRPOConfig, grpo_update, make_optimizer

from grpo_helpers import observation, recorded_episode, sample, tiny_policy

# The gripper starts left or right of the cube; the first action dimension must point back at it:
# one of the two lowest of 8 bins on the left context, one of the two highest on the right. A
# uniform policy succeeds a quarter of the time; only a policy that reads its input can exceed 1/2.
CONTEXTS = (-0.15, 0.15)
TARGET_BINS = ({0, 1}, {6, 7})
TEMPERATURE = 1.0
GROUP = 8
ITERATIONS = 25


def _success(context: int, tokens: torch.Tensor) -> bool:
    return int(tokens[0, 0]) in TARGET_BINS[context]


def _sampled_success(policy, generator: torch.Generator, n: int = 200) -> float:
    observations = [observation(x) for x in CONTEXTS for _ in range(n)]
    tokens, _ = sample(policy, observations, TEMPERATURE, generator)
    return float(np.mean([_success(i // n, tokens[i]) for i in range(len(observations))]))


def _iteration(policy, iteration: int, rng: np.random.Generator, generator: torch.Generator):
    """Four groups (two initial states per context, jittered), GROUP rollouts each, binary reward."""
    episodes, successes, groups = [], [], []
    for group, context in enumerate((0, 0, 1, 1)):
        obs = observation(CONTEXTS[context] + rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02))
        tokens, log_probs = sample(policy, [obs] * GROUP, TEMPERATURE, generator)
        for t, lp in zip(tokens, log_probs):
            success = _success(context, t)
            episodes.append(recorded_episode(obs, t, lp, success, tag=group))
            successes.append(success)
            groups.append((iteration, group))
    return episodes, [float(s) for s in successes], groups, successes


def test_grpo_iterations_raise_the_success_of_the_sampled_policy():
    policy = tiny_policy(seed=0, chunk_size=1)
    config = GRPOConfig(group_size=GROUP, batch_size=4 * GROUP, epochs=2, minibatch_size=4 * GROUP, lr=1e-2,
                        temperature=TEMPERATURE)
    optimizer = make_optimizer(policy, config)  # one across iterations, as the adapt flow keeps it
    rng, rollouts = np.random.default_rng(0), torch.Generator().manual_seed(0)
    before = _sampled_success(policy, torch.Generator().manual_seed(1))

    kept = 0
    for iteration in range(ITERATIONS):
        episodes, rewards, groups, successes = _iteration(policy, iteration, rng, rollouts)
        result = grpo_update(policy, episodes, rewards, groups, config, successes=successes, optimizer=optimizer)
        kept += result.metrics["groups/kept"]

    after = _sampled_success(policy, torch.Generator().manual_seed(1))
    assert kept > ITERATIONS  # the filter let groups through: the update did run
    assert 0.15 < before < 0.35, before  # the uniform start it was built for
    # Above 0.6 only by using the context (one side alone gives 1/2); a reversed sign drives it towards 0.
    assert after > before + 0.3 and after > 0.6, (before, after)
