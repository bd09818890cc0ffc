"""Intrinsic exploration bonuses, the paper's controls for Language-Guided Exploration: RND and ICM.

Both score an episode by how poorly a model trained on the episodes seen so far predicts it, so
rarely visited states (RND) or poorly understood transitions (ICM) earn a bonus b_i, and the
adapt flow rewards ``R_i + coef * b_i`` before GRPO's group-relative advantages.

Features are **low-dimensional**: ``obs["proprio"]`` (9: eef position, quaternion, fingers) and
``obs["object_poses"]`` flattened (n x 14), per ``Decision`` (one per policy call). The papers use
pixels; the low-dim state is what every task here exposes in every observation mode, and at
these sizes the models train in milliseconds on a CPU. Features are standardised with running
statistics (Welford) updated by ``update`` and clipped to [-5, 5], as RND does.

* **RND** (Burda et al. 2019): a fixed random target net f and a trained predictor f_hat on the
  standardised features x. Per decision e(x) = ||f_hat(x) - f(x)||^2 / d_out; the predictor
  regresses f on every decision of the iteration. The episode's bonus is the mean of e over its
  decisions, divided by a running standard deviation of e (the paper normalises the intrinsic
  reward the same way), so ``coef`` does not depend on the feature scale.
* **ICM** (Pathak et al. 2017): an encoder phi, an inverse model g(phi(x_t), phi(x_{t+1})) -> a_t
  and a forward model F(phi(x_t), a_t) -> phi(x_{t+1}), trained on
  ``(1 - beta) L_inv + beta L_fwd`` (beta 0.2); the forward target is detached, so the encoder
  learns only what the inverse model needs (features the agent controls). Transitions are
  consecutive decisions of one episode; a_t is the mean of the executed actions of decision t's
  chunk (decoded from its tokens), the continuous-action form of ICM, with a mean-squared inverse
  loss. Per transition e = ||F(phi(x_t), a_t) - phi(x_{t+1})||^2 / 2; the episode's bonus is the
  mean over its transitions (0 for an episode of one decision), normalised like RND's.

Per-episode *means*, not sums: failed episodes run to the step limit, and a sum would reward
length rather than novelty.

``bonus(episodes) -> (N,)`` never trains; ``update(episodes) -> metrics`` does one iteration's
training. The networks are built on the first call, when the feature and action sizes are known;
``state_tensors``/``save``/``load`` round-trip everything (weights, Adam state, statistics)
through safetensors, with the sizes in its metadata.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch import nn

from agentic_vla.config import positive_ints
from agentic_vla.errors import ConfigError
from agentic_vla.policy.tokenizer import ActionTokenizer

INTRINSIC_KINDS = ("none", "rnd", "icm")


@dataclass
class IntrinsicConfig:
    kind: str = "rnd"  # "rnd" | "icm" ("none": no module)
    hidden: int = 64
    embedding: int = 32  # RND's output size, ICM's feature size
    lr: float = 1e-3
    epochs: int = 4  # passes over one iteration's decisions per update
    minibatch_size: int = 256
    icm_beta: float = 0.2  # weight of the forward loss against the inverse loss (Pathak et al.)
    n_action_bins: int = 256  # to decode the action tokens (the policy's n_action_bins)
    # The policy's action bounds, one range or one per dimension (a policy with fitted bounds:
    # TinyVLAConfig.action_normalization), so that tokens decode to the actions it executed.
    action_low: float | list[float] = -1.0
    action_high: float | list[float] = 1.0
    # The action each bin decodes to, one row of n_action_bins per dimension, for a policy whose
    # tokenizer is not uniform bins over [low, high] (OpenVLA's: n_bins - 1 centres, q01/q99);
    # None decodes with action_low/action_high.
    action_centres: list[list[float]] | None = None
    seed: int = 0  # network initialisation

    def __post_init__(self) -> None:
        if self.kind not in INTRINSIC_KINDS:
            raise ConfigError(f"IntrinsicConfig.kind must be one of {', '.join(INTRINSIC_KINDS)}, got {self.kind!r}")
        positive_ints(self, "hidden", "embedding", "epochs", "minibatch_size", "n_action_bins")
        if not self.lr > 0:
            raise ConfigError(f"IntrinsicConfig.lr must be positive, got {self.lr}")
        try:
            ActionTokenizer(self.n_action_bins, self.action_low, self.action_high)
        except (ValueError, TypeError) as exc:
            raise ConfigError(f"IntrinsicConfig.action_low/action_high: {exc}") from None
        if self.action_centres is not None:
            table = np.asarray(self.action_centres, dtype=np.float64)
            if table.ndim != 2 or table.shape[1] != self.n_action_bins or not np.isfinite(table).all():
                raise ConfigError(f"IntrinsicConfig.action_centres must be finite rows of n_action_bins="
                                  f"{self.n_action_bins} values, one per action dimension; got shape {table.shape}")
        if not 0.0 <= self.icm_beta <= 1.0:
            raise ConfigError(f"IntrinsicConfig.icm_beta must lie in [0, 1], got {self.icm_beta}")


# ---------------------------------------------------------------------- features
def observation_features(obs: dict) -> np.ndarray:
    """proprio (9) followed by the flattened object poses (n x 14): float32 (9 + 14 n,)."""
    return np.concatenate([np.asarray(obs["proprio"], dtype=np.float32).reshape(-1),
                           np.asarray(obs["object_poses"], dtype=np.float32).reshape(-1)])


def episode_features(episode) -> np.ndarray:
    """(T, F) features of an episode's decisions (T policy calls)."""
    if not episode.decisions:
        raise ValueError("an intrinsic bonus needs the decisions' observations: run the rollouts with "
                         "EpisodeRequest(record=True)")
    return np.stack([observation_features(d.obs) for d in episode.decisions])


class TableDecoder:
    """Bin ids -> actions by a per-dimension table (``IntrinsicConfig.action_centres``)."""

    def __init__(self, centres) -> None:
        self.centres = torch.as_tensor(np.asarray(centres), dtype=torch.float32)  # (action_dim, n_bins)

    def decode(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.centres[torch.arange(self.centres.shape[0]), tokens.long()]


def chunk_actions(episode, tokenizer: ActionTokenizer | TableDecoder) -> np.ndarray:
    """(T, action_dim): per decision, the mean of the actions its chunk executed (all of the chunk
    if none ran, which only the last decision of a cut episode can show)."""
    rows = []
    for d in episode.decisions:
        tokens = np.asarray(d.tokens)[: max(1, d.n_executed)]
        rows.append(tokenizer.decode(torch.from_numpy(tokens).long()).mean(dim=0).numpy())
    return np.stack(rows)


class RunningStats:
    """Running mean and variance (Welford, batched), kept as tensors for the checkpoint."""

    def __init__(self, size: int) -> None:
        self.count = torch.zeros(())
        self.mean = torch.zeros(size)
        self.m2 = torch.zeros(size)

    def update(self, x: torch.Tensor) -> None:
        n = float(x.shape[0])
        if n == 0:
            return
        batch_mean = x.mean(dim=0)
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        self.m2 = self.m2 + ((x - batch_mean) ** 2).sum(dim=0) + delta ** 2 * self.count * n / total
        self.count = total

    @property
    def std(self) -> torch.Tensor:
        if self.count < 2:
            return torch.ones_like(self.mean)
        return (self.m2 / (self.count - 1)).sqrt().clamp_min(1e-6)

    def tensors(self, prefix: str) -> dict[str, torch.Tensor]:
        return {f"{prefix}.count": self.count, f"{prefix}.mean": self.mean, f"{prefix}.m2": self.m2}

    def load(self, tensors: dict[str, torch.Tensor], prefix: str) -> None:
        self.count = tensors[f"{prefix}.count"]
        self.mean, self.m2 = tensors[f"{prefix}.mean"], tensors[f"{prefix}.m2"]


def _mlp(n_in: int, hidden: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                         nn.Linear(hidden, n_out))


# ---------------------------------------------------------------------- the modules
class IntrinsicModule:
    """Common machinery: lazy build, feature standardisation, bonus normalisation, checkpoints."""

    kind = ""

    def __init__(self, config: IntrinsicConfig) -> None:
        self.config = config
        self.tokenizer = (ActionTokenizer(config.n_action_bins, config.action_low, config.action_high)
                          if config.action_centres is None else TableDecoder(config.action_centres))
        self.obs_dim: int | None = None
        self.action_dim: int | None = None
        self.nets: nn.ModuleDict | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.obs_stats: RunningStats | None = None
        self.error_stats = RunningStats(1)  # of the per-decision errors: normalises the bonus

    # -- to implement
    def _build(self, obs_dim: int, action_dim: int) -> nn.ModuleDict:
        raise NotImplementedError

    def _errors(self, episode_x: torch.Tensor, episode_a: torch.Tensor) -> torch.Tensor:
        """Per-sample errors of one episode (decisions for RND, transitions for ICM), no grad."""
        raise NotImplementedError

    def _samples(self, xs: list[torch.Tensor], actions: list[torch.Tensor]) -> tuple[torch.Tensor, ...]:
        raise NotImplementedError

    def _loss(self, *minibatch: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    # -- shared
    def _ensure_built(self, obs_dim: int, action_dim: int) -> None:
        if self.nets is None:
            self.obs_dim, self.action_dim = obs_dim, action_dim
            with torch.random.fork_rng(devices=[]):  # the init is the config's; the global RNG is left alone
                torch.manual_seed(self.config.seed)
                self.nets = self._build(obs_dim, action_dim)
            trainable = [p for p in self.nets.parameters() if p.requires_grad]
            self.optimizer = torch.optim.Adam(trainable, lr=self.config.lr)
            self.obs_stats = RunningStats(obs_dim)
        elif (obs_dim, action_dim) != (self.obs_dim, self.action_dim):
            raise ValueError(f"{self.kind.upper()} was built for {self.obs_dim} features and {self.action_dim}-dim "
                             f"actions, these episodes have {obs_dim} and {action_dim}: one module per task")

    def _inputs(self, episodes: Sequence) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        features = [torch.from_numpy(episode_features(e)) for e in episodes]
        actions = [torch.from_numpy(chunk_actions(e, self.tokenizer)) for e in episodes]
        self._ensure_built(features[0].shape[1], actions[0].shape[1])
        return features, actions

    def _standardise(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self.obs_stats.mean) / self.obs_stats.std).clamp(-5.0, 5.0)

    @torch.no_grad()
    def bonus(self, episodes: Sequence) -> np.ndarray:
        """(N,) the intrinsic bonus of each episode under the current model (no training)."""
        if not episodes:
            return np.zeros(0)
        features, actions = self._inputs(episodes)
        scale = float(self.error_stats.std[0]) if self.error_stats.count >= 2 else 1.0
        out = []
        for x, a in zip(features, actions):
            errors = self._errors(self._standardise(x), a)
            out.append(float(errors.mean()) / scale if len(errors) else 0.0)
        return np.asarray(out)

    def update(self, episodes: Sequence, seed: int = 0) -> dict[str, float]:
        """Train on the episodes' decisions for ``config.epochs`` passes; returns mean losses."""
        if not episodes:
            return {}
        features, actions = self._inputs(episodes)
        self.obs_stats.update(torch.cat(features))
        standardised = [self._standardise(x) for x in features]
        with torch.no_grad():
            errors = torch.cat([self._errors(x, a) for x, a in zip(standardised, actions)])
        self.error_stats.update(errors.reshape(-1, 1))
        samples = self._samples(standardised, actions)
        n = len(samples[0])
        if n == 0:
            return {f"intrinsic/{self.kind}_samples": 0.0}
        generator = torch.Generator().manual_seed(seed)
        logged: dict[str, list[float]] = {}
        self.nets.train()
        for _ in range(self.config.epochs):
            order = torch.randperm(n, generator=generator)
            for start in range(0, n, self.config.minibatch_size):
                index = order[start:start + self.config.minibatch_size]
                loss, metrics = self._loss(*(s[index] for s in samples))
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                for key, value in metrics.items():
                    logged.setdefault(key, []).append(value)
        result = {key: float(np.mean(values)) for key, values in logged.items()}
        result[f"intrinsic/{self.kind}_samples"] = float(n)
        return result

    # -- checkpoints
    def state_tensors(self) -> dict[str, torch.Tensor]:
        if self.nets is None:
            return {}
        tensors = {f"net.{k}": v.detach().clone() for k, v in self.nets.state_dict().items()}
        for index, values in self.optimizer.state_dict()["state"].items():
            for name, value in values.items():
                tensors[f"optim.{index}.{name}"] = torch.as_tensor(value).detach().clone()
        tensors.update(self.obs_stats.tensors("obs_stats"))
        tensors.update(self.error_stats.tensors("error_stats"))
        return {k: v.contiguous() for k, v in tensors.items()}

    def metadata(self) -> dict[str, str]:
        return {"kind": self.kind, "obs_dim": str(self.obs_dim), "action_dim": str(self.action_dim),
                "config": json.dumps(self.config.__dict__)}

    def save(self, path: str | Path) -> Path | None:
        """Write the state to ``path`` (safetensors); None (nothing written) before the first call."""
        from safetensors.torch import save_file

        if self.nets is None:
            return None
        path = Path(path)
        save_file(self.state_tensors(), str(path), metadata=self.metadata())
        return path

    def load(self, path: str | Path) -> "IntrinsicModule":
        """Restore the state ``save`` wrote (the module's config must be of the same kind)."""
        from safetensors import safe_open
        from safetensors.torch import load_file

        path = Path(path)
        try:
            with safe_open(str(path), framework="pt") as handle:
                meta = handle.metadata() or {}
            tensors = load_file(str(path))
        except Exception as exc:  # a truncated or foreign file: say which and why
            raise ValueError(f"cannot read the intrinsic-module checkpoint {path}: {exc}") from exc
        if meta.get("kind") != self.kind:
            raise ValueError(f"{path} holds a {meta.get('kind')!r} module, not {self.kind!r}")
        self._ensure_built(int(meta["obs_dim"]), int(meta["action_dim"]))
        self.nets.load_state_dict({k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")})
        state: dict[int, dict[str, torch.Tensor]] = {}
        for key, value in tensors.items():
            if key.startswith("optim."):
                _, index, name = key.split(".", 2)
                state.setdefault(int(index), {})[name] = value
        self.optimizer.load_state_dict({"state": state, "param_groups": self.optimizer.state_dict()["param_groups"]})
        self.obs_stats.load(tensors, "obs_stats")
        self.error_stats.load(tensors, "error_stats")
        return self


class RNDBonus(IntrinsicModule):
    """Random Network Distillation on the low-dim features (see the module docstring)."""

    kind = "rnd"

    def _build(self, obs_dim: int, action_dim: int) -> nn.ModuleDict:
        c = self.config
        nets = nn.ModuleDict({"target": _mlp(obs_dim, c.hidden, c.embedding),
                              "predictor": _mlp(obs_dim, c.hidden, c.embedding)})
        for p in nets["target"].parameters():  # the target stays random: that is the method
            p.requires_grad_(False)
        return nets

    def _prediction_error(self, x: torch.Tensor) -> torch.Tensor:
        return (self.nets["predictor"](x) - self.nets["target"](x)).pow(2).mean(dim=-1)

    def _errors(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self._prediction_error(x)

    def _samples(self, xs, actions):
        return (torch.cat(xs),)

    def _loss(self, x):
        loss = self._prediction_error(x).mean()
        return loss, {"intrinsic/rnd_loss": loss.item()}


class ICMBonus(IntrinsicModule):
    """Intrinsic Curiosity Module on the low-dim features (see the module docstring)."""

    kind = "icm"

    def _build(self, obs_dim: int, action_dim: int) -> nn.ModuleDict:
        c = self.config
        return nn.ModuleDict({"encoder": _mlp(obs_dim, c.hidden, c.embedding),
                              "inverse_model": _mlp(2 * c.embedding, c.hidden, action_dim),
                              "forward_model": _mlp(c.embedding + action_dim, c.hidden, c.embedding)})

    def _forward_error(self, x, a, x_next, detach_target: bool = True) -> torch.Tensor:
        phi, phi_next = self.nets["encoder"](x), self.nets["encoder"](x_next)
        if detach_target:
            phi_next = phi_next.detach()
        predicted = self.nets["forward_model"](torch.cat([phi, a], dim=-1))
        return 0.5 * (predicted - phi_next).pow(2).sum(dim=-1)

    def _errors(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self._forward_error(x[:-1], a[:-1], x[1:])

    def _samples(self, xs, actions):
        # Transitions never cross episodes: (x_t, a_t, x_{t+1}) within each one.
        return (torch.cat([x[:-1] for x in xs]), torch.cat([a[:-1] for a in actions]),
                torch.cat([x[1:] for x in xs]))

    @torch.no_grad()
    def forward_loss(self, episodes: Sequence) -> float:
        """Mean forward-model error over the episodes' transitions, unnormalised (monitoring, tests)."""
        features, actions = self._inputs(episodes)
        return float(torch.cat([self._errors(self._standardise(x), a) for x, a in zip(features, actions)]).mean())

    def _loss(self, x, a, x_next):
        phi, phi_next = self.nets["encoder"](x), self.nets["encoder"](x_next)
        inverse = self.nets["inverse_model"](torch.cat([phi, phi_next], dim=-1))
        inverse_loss = (inverse - a).pow(2).mean()
        predicted = self.nets["forward_model"](torch.cat([phi, a], dim=-1))
        forward_loss = 0.5 * (predicted - phi_next.detach()).pow(2).sum(dim=-1).mean()
        beta = self.config.icm_beta
        loss = (1.0 - beta) * inverse_loss + beta * forward_loss
        return loss, {"intrinsic/icm_forward_loss": forward_loss.item(),
                      "intrinsic/icm_inverse_loss": inverse_loss.item()}


def make_intrinsic(config: IntrinsicConfig) -> IntrinsicModule | None:
    """The module a config names; None for kind "none"."""
    if config.kind == "none":
        return None
    return {"rnd": RNDBonus, "icm": ICMBonus}[config.kind](config)
