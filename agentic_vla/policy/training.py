"""Supervised pre-training (behaviour cloning) of a token policy on ``Demo`` episodes.

Every step t of every demo is one sample: the observation at t and, as target, the action chunk
a[t : t + H] tokenised. Chunks that run past the end of the demo are masked there rather than
padded with copies of the last action: after the final step the expert did nothing we could copy.

With ``suggestion_fraction > 0`` that share of samples also carries a hindsight suggestion, the
expert's own next motion in words (``agentic_vla.policy.relabel``), so that the policy learns to
act on the suggestions Language-Guided Exploration gives it.

Demos from a perturbed expert (``agentic_vla.experts.perturb``) list their detours: the chunk steps
that fall inside a detour count in the loss only for samples inside that detour that carry a
suggestion (its direction), since the detour's direction is random and only its suggestion explains
it (plain demos: nothing changes).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from agentic_vla.data.demo import Demo
from agentic_vla.errors import ConfigError
from agentic_vla.policy.batch import PolicyInput, collate
from agentic_vla.policy.history import history_index
from agentic_vla.policy.relabel import attach_suggestions, detour_mask, hindsight_suggestions
from agentic_vla.policy.tokenizer import ActionTokenizer
from agentic_vla.progress import bar as progress_bar  # redraws every few seconds when piped


@dataclass
class TrainConfig:
    # fewer steps leave TinyVLA under-fitting its demos (results/bc_recipe)
    steps: int = 5000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100  # linear warm-up, then cosine decay to lr / 10
    grad_clip: float = 1.0
    # Gaussian noise (metres) on the gripper and object positions, applied consistently to the
    # relative positions, the labels unchanged. Every base in results/ was trained with 3 mm; 0 scores
    # higher on the robosuite bases with 50 demos, where the noise blurs the offsets that decide a
    # grasp (docs/recipe.md, "Training position noise").
    position_noise: float = 0.003
    # Half-width (metres) of a uniform horizontal shift of the whole scene per sample: the gripper and
    # every object move together, so relative positions and the expert's delta actions stay what they
    # were; what changes is only where on the table it happens, which new placements also change.
    # 0 (the default) leaves absolute positions as recorded.
    scene_shift: float = 0.0
    seed: int = 0
    log_every: int = 50
    # Share of samples given a hindsight suggestion; 0 trains on instructions alone (as before).
    suggestion_fraction: float = 0.0
    # Std, in bins, of a Gaussian over the action bins used as the target instead of the one-hot bin
    # (HL-Gauss): neighbouring bins then share the signal, which one-hot cross-entropy ignores, and
    # held-out Lift success rose with it (results/bc_recipe). 0 trains on one-hot targets.
    target_sigma_bins: float = 2.0
    # Decay of an exponential moving average of the weights (Polyak averaging, as Diffusion Policy
    # and ACT-style BC use), which is what the policy ends with; None keeps the last step's weights.
    ema_decay: float | None = None
    # Share of samples (of a policy with history_steps) trained with no history, i.e. no motion:
    # ChauffeurNet's past-motion dropout. A policy that sees its past motion can fit the demos by
    # continuing it (the copycat problem of BC with histories) instead of reading the scene.
    history_dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.steps < 1 or self.batch_size < 1 or self.log_every < 1:
            raise ConfigError(f"TrainConfig: steps, batch_size and log_every must be positive integers; got "
                              f"steps={self.steps}, batch_size={self.batch_size}, log_every={self.log_every}")
        if not 0.0 <= self.history_dropout <= 1.0:
            raise ConfigError(f"TrainConfig: history_dropout is a share, in [0, 1]; got {self.history_dropout}")
        if not 0.0 <= self.suggestion_fraction <= 1.0:
            raise ConfigError(f"TrainConfig: suggestion_fraction is a share, in [0, 1]; got {self.suggestion_fraction}")
        if self.target_sigma_bins < 0:
            raise ConfigError(f"TrainConfig: target_sigma_bins is a std in bins, >= 0 (0: one-hot targets); "
                              f"got {self.target_sigma_bins}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ConfigError(f"TrainConfig: ema_decay is a decay in (0, 1), e.g. 0.999, or None (no average); "
                              f"got {self.ema_decay}")
        if self.lr <= 0 or self.position_noise < 0 or self.scene_shift < 0:
            raise ConfigError(f"TrainConfig: lr must be positive, position_noise and scene_shift non-negative; got "
                              f"lr={self.lr}, position_noise={self.position_noise}, scene_shift={self.scene_shift}")


@dataclass
class ChunkDataset:
    inputs: PolicyInput  # one row per demo step
    targets: torch.Tensor  # (N, H, action_dim) long token ids
    valid: torch.Tensor  # (N, H) bool, False where the chunk runs past the end of its demo

    def __len__(self) -> int:
        return len(self.targets)


def build_chunk_dataset(demos: list[Demo], chunk_size: int, tokenizer: ActionTokenizer,
                        image_keys: tuple[str, ...] = (), history_steps: int = 0) -> ChunkDataset:
    """One sample per demo step; with ``history_steps`` each also carries the observation of step
    ``history_index(t, history_steps)``, the one a rollout shows the policy there."""
    if not demos:
        raise ValueError("build_chunk_dataset needs at least one demo")
    observations, history, names, instructions, targets, valid = [], [], [], [], [], []
    for d, demo in enumerate(demos):
        for key in ("proprio", "object_poses", *image_keys):
            if key not in demo.obs:
                raise ValueError(f"demo {d} ({demo.task_name}) has no obs[{key!r}]; it has {sorted(demo.obs)}")
        T = len(demo)
        # Index T-1 repeated past the end keeps the tensor rectangular; ``valid`` hides those entries.
        steps = torch.arange(T).unsqueeze(1) + torch.arange(chunk_size).unsqueeze(0)  # (T, H)
        targets.append(tokenizer.encode(demo.actions)[steps.clamp(max=T - 1)])
        valid.append(steps < T)
        for t in range(T):
            observations.append({key: demo.obs[key][t] for key in ("proprio", "object_poses", *image_keys)})
            if history_steps > 0:
                earlier = history_index(t, history_steps)
                history.append({key: demo.obs[key][earlier] for key in ("proprio", "object_poses")})
        names += [demo.object_names] * T
        instructions += [demo.instruction] * T
    return ChunkDataset(
        inputs=collate(observations, names, instructions, image_keys=image_keys,
                       history=history if history_steps > 0 else None),
        targets=torch.cat(targets),
        valid=torch.cat(valid),
    )


def augment(batch: PolicyInput, position_noise: float, generator: torch.Generator,
            scene_shift: float = 0.0) -> PolicyInput:
    """Jitter the gripper and object positions, keeping object-minus-gripper positions consistent;
    with ``scene_shift``, also move each sample's whole scene by one horizontal offset drawn
    uniformly from [-scene_shift, scene_shift]^2 (relative positions unchanged). A sample's history
    observation moves with it, so the motion it shows is the recorded one."""
    if position_noise == 0 and scene_shift == 0:
        return batch
    B, N = batch.object_mask.shape
    eef_shift = torch.randn(B, 3, generator=generator) * position_noise
    object_shift = torch.randn(B, N, 3, generator=generator) * position_noise
    if scene_shift > 0:
        scene = torch.zeros(B, 3)
        scene[:, 0:2] = (torch.rand(B, 2, generator=generator) * 2 - 1) * scene_shift
        eef_shift = eef_shift + scene
        object_shift = object_shift + scene.unsqueeze(1)

    def shifted(proprio: torch.Tensor, poses: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        proprio, poses = proprio.clone(), poses.clone()
        proprio[:, 0:3] += eef_shift
        poses[..., 0:3] += object_shift
        poses[..., 7:10] += object_shift - eef_shift.unsqueeze(1)
        return proprio, poses

    proprio, poses = shifted(batch.proprio, batch.object_poses)
    history = {}
    if batch.has_history:
        history_proprio, history_poses = shifted(batch.history_proprio, batch.history_object_poses)
        history = {"history_proprio": history_proprio, "history_object_poses": history_poses}
    return replace(batch, proprio=proprio, object_poses=poses, **history)


def drop_history(batch: PolicyInput, share: float, generator: torch.Generator) -> PolicyInput:
    """``batch`` with the history of a random ``share`` of its samples set to their current
    observation (no motion), drawn from ``generator``; unchanged without history or at share 0."""
    if share == 0 or not batch.has_history:
        return batch
    dropped = torch.rand(len(batch), generator=generator) < share
    history_proprio = torch.where(dropped.unsqueeze(-1), batch.proprio, batch.history_proprio)
    history_poses = torch.where(dropped.view(-1, 1, 1), batch.object_poses, batch.history_object_poses)
    return replace(batch, history_proprio=history_proprio, history_object_poses=history_poses)


@functools.lru_cache(maxsize=8)
def _gaussian_table(n_bins: int, sigma_bins: float) -> torch.Tensor:
    bins = torch.arange(n_bins, dtype=torch.float32)
    return torch.softmax(-0.5 * ((bins - bins.unsqueeze(-1)) / sigma_bins) ** 2, dim=-1)


def gaussian_bin_targets(targets: torch.Tensor, n_bins: int, sigma_bins: float) -> torch.Tensor:
    """(..., n_bins) target distributions: a Gaussian of std ``sigma_bins`` around each target bin,
    cut to the valid bins and renormalised (HL-Gauss, Farebrother et al. 2024).

    Row ``t`` of one (n_bins, n_bins) table, built once per (n_bins, sigma)."""
    return _gaussian_table(n_bins, float(sigma_bins))[targets.long()]


def bc_loss(policy, batch: PolicyInput, targets: torch.Tensor, valid: torch.Tensor,
            target_sigma_bins: float = 0.0) -> tuple[torch.Tensor, dict]:
    """Mean token cross-entropy over valid chunk steps, and the token accuracy (argmax == target).

    ``target_sigma_bins > 0``: cross-entropy against ``gaussian_bin_targets`` instead of the one-hot bin."""
    # An autoregressive policy conditions each token on the ones before it: it needs the targets.
    logits = policy(batch, targets) if getattr(policy, "teacher_forced", False) else policy(batch)  # (B, H, A, K)
    if target_sigma_bins > 0:
        soft = gaussian_bin_targets(targets, logits.shape[-1], target_sigma_bins)
        ce = -(soft * torch.log_softmax(logits, dim=-1)).sum(-1)
    else:
        ce = F.cross_entropy(logits.flatten(0, 2), targets.flatten(), reduction="none").view(targets.shape)
    weight = valid.unsqueeze(-1).expand_as(ce).float()
    # clamped: a batch of short branch segments can be fully masked; its loss is then 0, not NaN
    count = weight.sum().clamp(min=1.0)
    loss = (ce * weight).sum() / count
    with torch.no_grad():
        accuracy = ((logits.argmax(-1) == targets).float() * weight).sum() / count
    return loss, {"loss": loss.item(), "token_accuracy": accuracy.item()}


def ema_update(average: dict[str, torch.Tensor], current: dict[str, torch.Tensor], step: int, decay: float) -> None:
    """average <- d * average + (1 - d) * current for floating tensors, in place, with the usual warm-up
    d = min(decay, (1 + step) / (10 + step)) so that the first steps' random weights fade quickly."""
    d = min(decay, (1 + step) / (10 + step))
    for key, value in current.items():
        if value.is_floating_point():
            average[key].mul_(d).add_(value.detach(), alpha=1.0 - d)
        else:
            average[key].copy_(value)


def train_supervised(policy, demos: list[Demo], config: TrainConfig = TrainConfig(),
                     progress: bool = True) -> list[dict]:
    """Behaviour cloning with AdamW; returns one record per ``log_every`` steps (and the last step).

    Each record holds ``step``, ``loss`` and ``token_accuracy`` averaged since the previous record,
    ``lr`` and ``time_s``. Deterministic given ``config.seed`` (single-threaded CPU); leaves the
    policy in eval mode. With ``suggestion_fraction > 0`` it also sets the policy config's
    ``trained_with_suggestions`` (where the config has that field); it never clears it. A policy
    that asks for normalisation and has no ``norm_stats`` yet fits them on ``demos`` first
    (``fit_normalization``); one that has them (a base being fine-tuned) keeps them. With
    ``ema_decay`` the policy ends with the moving average of its weights (the records log the online ones).
    """
    fit_normalization = getattr(policy, "fit_normalization", None)
    if fit_normalization is not None:  # before the targets are tokenised: the bounds set the bins
        fit_normalization(demos)
    image_keys = policy.config.image_keys if getattr(policy.config, "use_images", False) else ()
    data = build_chunk_dataset(demos, policy.config.chunk_size, policy.tokenizer, image_keys,
                               int(getattr(policy.config, "history_steps", 0)))
    hindsight = hindsight_suggestions(demos, policy.config.chunk_size) if config.suggestion_fraction > 0 else None
    in_detour, own_detour = detour_mask(demos, policy.config.chunk_size)
    detours = (in_detour, own_detour) if bool(in_detour.any()) else None
    torch.manual_seed(config.seed)  # dropout draws from the global generator
    generator = torch.Generator().manual_seed(config.seed)

    optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)

    def lr_factor(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        progress_ = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress_))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_factor)

    average = ({k: v.detach().clone() for k, v in policy.state_dict().items()}
               if config.ema_decay is not None else None)
    policy.train()
    history, window, start = [], [], time.perf_counter()
    bar = progress_bar(range(config.steps), desc="sft", disable=not progress, unit="step")
    for step in bar:
        index = torch.randint(len(data), (config.batch_size,), generator=generator)
        batch = augment(data.inputs.select(index), config.position_noise, generator, config.scene_shift)
        batch = drop_history(batch, config.history_dropout, generator)
        if hindsight is not None:
            batch = attach_suggestions(batch, [hindsight[i] for i in index.tolist()], config.suggestion_fraction,
                                       generator)
        valid = data.valid[index]
        if detours is not None:
            suggested = torch.tensor([s is not None for s in batch.suggestions]).unsqueeze(1)
            valid = valid & ~(detours[0][index] & ~(detours[1][index] & suggested))
        loss, metrics = bc_loss(policy, batch, data.targets[index], valid, target_sigma_bins=config.target_sigma_bins)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), config.grad_clip)
        optimizer.step()
        scheduler.step()
        if average is not None:
            ema_update(average, policy.state_dict(), step, config.ema_decay)
        window.append(metrics)

        if (step + 1) % config.log_every == 0 or step + 1 == config.steps:
            record = {
                "step": step + 1,
                "loss": sum(m["loss"] for m in window) / len(window),
                "token_accuracy": sum(m["token_accuracy"] for m in window) / len(window),
                "lr": scheduler.get_last_lr()[0],
                "time_s": time.perf_counter() - start,
            }
            history.append(record)
            window = []
            # refresh=False: a forced redraw per record is what flooded piped logs
            bar.set_postfix(loss=f"{record['loss']:.3f}", acc=f"{record['token_accuracy']:.3f}", refresh=False)
    if average is not None:
        policy.load_state_dict(average)
    policy.eval()
    if config.suggestion_fraction > 0 and hasattr(policy.config, "trained_with_suggestions"):
        # Persisted with the config, so LGE can tell a base that learnt suggestions from one that did not.
        policy.config.trained_with_suggestions = True
    return history
