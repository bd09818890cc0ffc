"""Stage: intrinsic exploration bonuses (RND or ICM), the controls that replace LGE.

Per iteration, on the recorded training rollouts: score each episode with the module as it is
(``bonus``), then train the module on them (``update``), and hand GRPO

    R_i = R_ext_i + coef * b_i

so the bonus is part of the trajectory reward before the group-relative advantages. Scoring
before training is the usual order: an episode is novel with respect to what came before it.
The models, features and normalisation are in ``agentic_vla.rl.intrinsic``. The module's state
lives in each iteration's checkpoint as ``intrinsic.safetensors`` (``load_intrinsic``), so a
resumed run continues with the module it had.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from prefect import task
from prefect.cache_policies import NO_CACHE

from agentic_vla.policy.tokenizer import ActionTokenizer
from agentic_vla.rl.intrinsic import IntrinsicConfig, IntrinsicModule, make_intrinsic
from agentic_vla.rollout import Episode
from tasks.artifacts import publish_table

CHECKPOINT_FILE = "intrinsic.safetensors"


@dataclass
class IntrinsicRewards:
    rewards: np.ndarray  # (N,) R_ext + coef * bonus: what GRPO is given
    bonus: np.ndarray  # (N,) b_i, before the coefficient
    metrics: dict[str, float]


def intrinsic_config(kind: str, policy, seed: int = 0) -> IntrinsicConfig:
    """The module config for a run: the bonus kind, the policy's action bins and bounds (to decode
    its tokens into the actions it executed) and the run's seed (network initialisation)."""
    tokenizer = getattr(policy, "tokenizer", None)
    n_bins = int(getattr(policy.config, "n_action_bins", 256))
    bounds = {}
    if isinstance(tokenizer, ActionTokenizer):
        bounds = {"action_low": tokenizer.low.tolist(), "action_high": tokenizer.high.tolist()}
    elif callable(getattr(tokenizer, "decode", None)):  # another layout (OpenVLA's): tabulate every bin
        action_dim = int(getattr(policy.config, "action_dim", 7))
        every_bin = torch.arange(n_bins).unsqueeze(-1).expand(n_bins, action_dim)
        bounds = {"action_centres": torch.as_tensor(tokenizer.decode(every_bin)).T.tolist()}
    return IntrinsicConfig(kind=kind, n_action_bins=n_bins, seed=seed, **bounds)


def load_intrinsic(config: IntrinsicConfig, checkpoint: Path | None = None) -> IntrinsicModule | None:
    """The module ``config`` names (None for "none"), with the state saved in ``checkpoint``
    (an iteration folder) where there is one; a checkpoint without the file starts it fresh."""
    module = make_intrinsic(config)
    if module is not None and checkpoint is not None and (checkpoint / CHECKPOINT_FILE).is_file():
        module.load(checkpoint / CHECKPOINT_FILE)
    return module


def intrinsic_rewards(module: IntrinsicModule, episodes: Sequence[Episode], rewards: Sequence[float],
                      coef: float, seed: int = 0) -> IntrinsicRewards:
    """Bonus each episode, then train the module on them; returns the rewards GRPO optimises."""
    extrinsic = np.asarray(rewards, dtype=np.float64)
    if len(extrinsic) != len(episodes):
        raise ValueError(f"{len(episodes)} episodes but {len(extrinsic)} rewards")
    bonus = module.bonus(episodes)
    metrics = module.update(episodes, seed=seed)
    metrics.update({"intrinsic/bonus_mean": float(bonus.mean()), "intrinsic/bonus_std": float(bonus.std()),
                    "rollout/extrinsic_reward_mean": float(extrinsic.mean())})
    return IntrinsicRewards(extrinsic + coef * bonus, bonus, metrics)


@task(name="intrinsic-bonus", cache_policy=NO_CACHE, task_run_name="intrinsic bonus {module.kind} ({iteration})")
def intrinsic_rewards_task(module: IntrinsicModule, episodes: Sequence[Episode], rewards: Sequence[float],
                           coef: float, seed: int = 0, iteration: int = 0) -> IntrinsicRewards:
    result = intrinsic_rewards(module, episodes, rewards, coef, seed)
    publish_table([{"episode": i, "group": str(e.request.tag), "success": e.success,
                    "extrinsic": round(float(r), 4), "bonus": round(float(b), 4),
                    "reward": round(float(t), 4)}
                   for i, (e, r, b, t) in enumerate(zip(episodes, rewards, result.bonus, result.rewards))],
                  f"intrinsic-{iteration}", f"iteration {iteration}: {module.kind.upper()} bonus per episode "
                                            f"(reward = extrinsic + {coef} x bonus)")
    return result
