"""``LearnedProgressCritic``: sub-goal progress learned from demonstrations, from observations only.

The paper's VLAC is a learned critic, so its progress estimates are noisy; the embedded state
critic (``state_progress``) is exact. This critic sits in between: a small MLP trained only on
demonstrations (e.g. the scripted-expert demos of ``agentic-vla collect``), which at inference
sees what the policy sees in low-dim mode and nothing else, so that ARS can be exercised on an
imperfect signal on a CPU.

**Inputs (no privileged state).** For sub-goal k at one step, the feature vector is built from
``obs["proprio"]`` (eef height, finger joints), ``obs["object_poses"]`` (the sub-goal object's
position relative to the gripper and its height; the target's position relative to the object
and to the gripper), the episode's first observation (kept at ``begin_episode``: eef and object
displacement since the start, as VLAC compares against the first frame), the sub-goal's skill
(one-hot over ``SKILLS``) and which rows are its object and target, found by matching the
sub-goal's phrases against ``CriticContext.object_names`` (``critics.matching``; word overlap,
optionally MiniLM). Horizontal world positions and orientations are left out so that a few demos
generalise across initial states. It never reads ``CriticContext.env`` (``requires_env =
False``), the step counter, or simulator state: a rollout worker could run it on a recording.

**Labels (from the demonstrations themselves, VLAC-style time progress).** Each demo is split
into its sub-goals (from the decomposer, the rule-based one by default) at boundaries found in the
demonstrated actions and observations, walked in order with a cursor:

* ``reach`` ends where the demonstrated gripper command next switches to *close* (action[6] > 0);
* ``grasp`` ends where the fingers stop closing after that (finger gap changing < 0.5 mm/step);
* ``lift`` ends where the end-effector first gets within 10% of its highest rise between the
  grasp and the next release (or the demo's end);
* ``place``, ``push``, ``open``, ``close``, ``turn_on``, ``turn_off`` end where the gripper
  command next switches to *open* (the release), or at the demo's end;
* a boundary the events do not give is interpolated evenly between its known neighbours, and the
  last sub-goal always ends on the demo's last step (demos end on their first successful step).

Within its segment [b_(k-1), b_k] sub-goal k's label is normalised time (t - b_(k-1)) / (b_k -
b_(k-1)); it is 0 before the segment and 1 after it. **Negatives:** for a share of the samples
(``negative_fraction``) of object skills (reach, grasp, lift, place, push) the sub-goal's object
is moved 8-20 cm horizontally in the observation (its world and gripper-relative positions, and so
its displacement since the start) and the label set to 0: a state where the object is not where
the demonstration had it is not progress, so the critic cannot answer from the arm's motion alone.

Loss: binary cross-entropy on these soft labels; features standardised with the training set's
mean and spread (stored with the weights). ``save`` writes ``model.safetensors`` and
``config.json`` (no pickle); ``LearnedProgressCritic(path=DIR)`` - the ``"learned"`` kind's
option - loads them, with a ``ConfigError`` for a missing or corrupt folder.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from agentic_vla.config import positive_ints
from agentic_vla.critics.matching import Candidate, PhraseMatcher
from agentic_vla.critics.protocol import CriticContext
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SKILLS, SubGoal

logger = logging.getLogger("agentic_vla.critics")

FEATURE_VERSION = 1
OBJECT_SKILLS = ("reach", "grasp", "lift", "place", "push")
RELEASE_SKILLS = ("place", "push", "open", "close", "turn_on", "turn_off")
WEIGHTS_FILE, CONFIG_FILE = "model.safetensors", "config.json"
# eef height 1 | finger joints 2 | eef - eef_start 3 | object - eef 3 | object height 1 |
# object - object_start 3 | target - object 3 | target - eef 3 | has_object, has_target 2 | skill one-hot
FEATURE_DIM = 1 + 2 + 3 + 3 + 1 + 3 + 3 + 3 + 2 + len(SKILLS)


@dataclass(frozen=True)
class LearnedCriticConfig:
    hidden: int = 128  # units in each of the two hidden layers
    train_steps: int = 1500  # Adam steps (minibatches)
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    negative_fraction: float = 0.3  # extra displaced-object samples, as a share of the positives
    negative_offset: tuple[float, float] = (0.08, 0.20)  # m, horizontal displacement of a negative
    settle_tolerance: float = 5e-4  # m/step of finger-gap change below which the fingers have settled
    lift_fraction: float = 0.9  # lift is done at this share of the highest rise before release
    use_text_encoder: bool = False  # MiniLM tie-breaks when matching phrases to object names
    seed: int = 0

    def __post_init__(self) -> None:
        positive_ints(self, "hidden", "train_steps", "batch_size")
        if not self.lr > 0 or self.weight_decay < 0:
            raise ConfigError(f"LearnedCriticConfig: lr must be > 0 and weight_decay >= 0 (got {self.lr}, "
                              f"{self.weight_decay})")
        if not 0.0 <= self.negative_fraction <= 2.0:
            raise ConfigError(f"LearnedCriticConfig.negative_fraction must lie in [0, 2], got {self.negative_fraction}")
        low, high = self.negative_offset
        if not 0 < low <= high:
            raise ConfigError(f"LearnedCriticConfig.negative_offset must be (min, max) metres with 0 < min <= max, "
                              f"got {self.negative_offset}")
        if not self.settle_tolerance > 0 or not 0 < self.lift_fraction <= 1:
            raise ConfigError("LearnedCriticConfig: settle_tolerance must be > 0 and lift_fraction in (0, 1]")

    def to_dict(self) -> dict:
        data = asdict(self)
        data["negative_offset"] = list(self.negative_offset)
        return data

    @classmethod
    def from_dict(cls, data: Mapping) -> "LearnedCriticConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown learned-critic option(s) {unknown}; known: {sorted(known)}")
        data = dict(data)
        if "negative_offset" in data:
            data["negative_offset"] = tuple(data["negative_offset"])
        return cls(**data)


# --------------------------------------------------------------------------- sub-goal grounding
def object_indices(subgoals: Sequence[SubGoal], object_names: Sequence[str],
                   matcher: PhraseMatcher) -> list[tuple[int | None, int | None]]:
    """(object row, target row) of each sub-goal among ``object_names``; None where nothing matches."""
    candidates = [Candidate(str(i), (name,)) for i, name in enumerate(object_names)]
    out = []
    for s in subgoals:
        rows = []
        for phrase in (s.object, s.target):
            found = matcher.match(phrase, candidates) if phrase.strip() else None
            rows.append(int(found.key) if found is not None and found.key is not None else None)
        out.append((rows[0], rows[1]))
    return out


def features(proprio: np.ndarray, object_poses: np.ndarray, start_proprio: np.ndarray,
             start_object_poses: np.ndarray, skill: str, rows: tuple[int | None, int | None]) -> np.ndarray:
    """The (FEATURE_DIM,) input for one sub-goal at one step. Observation arrays only."""
    proprio = np.asarray(proprio, dtype=np.float32).reshape(-1)
    poses = np.asarray(object_poses, dtype=np.float32).reshape(-1, 14)
    start_poses = np.asarray(start_object_poses, dtype=np.float32).reshape(-1, 14)
    eef = proprio[:3]
    obj_row, tgt_row = rows
    obj = poses[obj_row] if obj_row is not None and obj_row < len(poses) else None
    tgt = poses[tgt_row] if tgt_row is not None and tgt_row < len(poses) else None
    zero3 = np.zeros(3, np.float32)
    # Left out on purpose: horizontal world positions (scenes start at varied spots) and
    # orientations (a cube's yaw is random and symmetric, and the gripper turns to match it): a
    # critic trained on a few demos must not key on either.
    parts = [proprio[2:3], proprio[7:9], eef - np.asarray(start_proprio, np.float32).reshape(-1)[:3],
             obj[7:10] if obj is not None else zero3,
             obj[2:3] if obj is not None else np.zeros(1, np.float32),
             obj[:3] - start_poses[obj_row, :3] if obj is not None else zero3,
             tgt[:3] - obj[:3] if tgt is not None and obj is not None else zero3,
             tgt[:3] - eef if tgt is not None else zero3,
             np.array([obj is not None, tgt is not None], np.float32),
             np.eye(len(SKILLS), dtype=np.float32)[SKILLS.index(skill)]]
    return np.concatenate(parts).astype(np.float32)


# --------------------------------------------------------------------------- labels from demos
def _onsets(command: np.ndarray, closing: bool) -> list[int]:
    """Steps where the demonstrated gripper command switches to close (``closing``) or back to open."""
    closed = np.asarray(command) > 0
    before = np.concatenate([[False], closed[:-1]])
    switch = closed & ~before if closing else ~closed & before
    return [int(t) for t in np.flatnonzero(switch)]


def segment_boundaries(demo, subgoals: Sequence[SubGoal], config: LearnedCriticConfig | None = None) -> list[int]:
    """The step (observation index) at which each sub-goal of ``demo`` is done, from its gripper
    events and motion (see the module docstring); non-decreasing, the last = the demo's last step."""
    config = config or LearnedCriticConfig()
    command = np.asarray(demo.actions[:, 6])
    proprio = np.asarray(demo.obs["proprio"])
    last = len(command) - 1
    closes, opens = _onsets(command, True), _onsets(command, False)
    gap = proprio[:, 7] - proprio[:, 8]
    z = proprio[:, 2]
    bounds: list[int | None] = []
    cursor = 0
    pending_close: int | None = None  # a close onset ending a reach, which the grasp then settles

    def next_event(events: list[int], after: int) -> int | None:
        return next((e for e in events if e >= after), None)

    for k, s in enumerate(subgoals):
        b = None
        if s.skill == "reach":
            b = next_event(closes, cursor)
            pending_close = b
        elif s.skill == "grasp":
            onset = pending_close if pending_close is not None else next_event(closes, cursor)
            if onset is not None:
                b = min(onset + 2, last)  # the fingers take a step or two to start moving
                while b < last and abs(gap[b + 1] - gap[b]) >= config.settle_tolerance:
                    b += 1
            pending_close = None
        elif s.skill == "lift":
            release = next_event(opens, cursor)
            end = release if release is not None else last
            rise = z[cursor:end + 1] - z[cursor]
            if len(rise) and rise.max() > 0.005:
                b = cursor + int(np.argmax(rise >= config.lift_fraction * rise.max()))
        elif s.skill in RELEASE_SKILLS:
            b = next_event(opens, cursor)
            pending_close = None
        if b is not None:
            b = min(max(b, cursor), last)
            cursor = b
        bounds.append(b)
    bounds[-1] = last
    # Interpolate the boundaries the events did not give between their known neighbours.
    known = [(-1, 0)] + [(k, b) for k, b in enumerate(bounds) if b is not None]
    for k, b in enumerate(bounds):
        if b is None:
            left = max((kb for kb in known if kb[0] < k), key=lambda kb: kb[0])
            right = min((kb for kb in known if kb[0] > k), key=lambda kb: kb[0])
            share = (k - left[0]) / (right[0] - left[0])
            bounds[k] = int(round(left[1] + share * (right[1] - left[1])))
    for k in range(1, len(bounds)):
        bounds[k] = max(bounds[k], bounds[k - 1])
    return [int(b) for b in bounds]


def progress_labels(n_steps: int, bounds: Sequence[int]) -> np.ndarray:
    """(T, K) time-progress labels: 0 before a segment, normalised time within it, 1 after it."""
    t = np.arange(n_steps, dtype=np.float64)[:, None]
    starts = np.array([0] + list(bounds[:-1]), dtype=np.float64)[None, :]
    ends = np.array(bounds, dtype=np.float64)[None, :]
    span = np.maximum(ends - starts, 1e-9)
    labels = np.clip((t - starts) / span, 0.0, 1.0)
    return np.where(t >= ends, 1.0, labels)


# --------------------------------------------------------------------------- the model
def _torch():
    import torch
    return torch


def _build_mlp(hidden: int):
    nn = _torch().nn
    return nn.Sequential(nn.Linear(FEATURE_DIM, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(),
                         nn.Linear(hidden, 1))


@dataclass
class TrainingSummary:
    tasks: list[str]
    n_demos: int
    n_samples: int
    n_negatives: int
    final_loss: float
    wall_time_s: float
    subgoals: dict[str, list[dict]] = field(default_factory=dict)  # instruction -> sub-goals trained on


def _dataset(demos, subgoals_of, config: LearnedCriticConfig, matcher: PhraseMatcher, rng: np.random.Generator):
    xs, ys, n_neg = [], [], 0
    for demo in demos:
        if "proprio" not in demo.obs or "object_poses" not in demo.obs:
            raise ConfigError(f"demo of {demo.task_name} has no low-dim observations (proprio, object_poses): "
                              "the learned critic trains on low-dim demos (collect with --obs-mode lowdim)")
        subgoals = subgoals_of(demo.instruction)
        rows = object_indices(subgoals, demo.object_names, matcher)
        proprio, poses = np.asarray(demo.obs["proprio"]), np.asarray(demo.obs["object_poses"])
        labels = progress_labels(len(demo), segment_boundaries(demo, subgoals, config))
        for t in range(len(demo)):
            for k, s in enumerate(subgoals):
                xs.append(features(proprio[t], poses[t], proprio[0], poses[0], s.skill, rows[k]))
                ys.append(labels[t, k])
        # Negatives: the sub-goal's object displaced away from where the demonstration had it.
        eligible = [(t, k) for t in range(len(demo)) for k, s in enumerate(subgoals)
                    if s.skill in OBJECT_SKILLS and rows[k][0] is not None and labels[t, k] > 0]
        n = int(round(config.negative_fraction * len(demo) * len(subgoals)))
        if not eligible or n == 0:
            continue
        for i in rng.integers(0, len(eligible), size=n):
            t, k = eligible[i]
            angle = rng.uniform(0, 2 * np.pi)
            offset = rng.uniform(*config.negative_offset) * np.array([np.cos(angle), np.sin(angle), 0.0], np.float32)
            moved = poses[t].copy()
            row = rows[k][0]
            moved[row, 0:3] += offset
            moved[row, 7:10] += offset
            xs.append(features(proprio[t], moved, proprio[0], poses[0], subgoals[k].skill, rows[k]))
            ys.append(0.0)
            n_neg += 1
    return np.stack(xs).astype(np.float32), np.asarray(ys, np.float32), n_neg


class LearnedProgressCritic:
    """Demo-trained, observation-only progress critic. ``LearnedProgressCritic(path=DIR)`` loads one
    saved by ``save``; ``train_progress_critic`` makes a new one."""

    name = "learned (demo-trained, observations only)"
    requires_env = False

    def __init__(self, path: str | os.PathLike | None = None, *, model=None, mean: np.ndarray | None = None,
                 std: np.ndarray | None = None, config: LearnedCriticConfig | None = None,
                 summary: TrainingSummary | None = None, **unknown) -> None:
        if unknown:
            raise ConfigError(f"unknown learned-critic option(s) {sorted(unknown)}; the 'learned' kind takes "
                              "{'path': DIR} (a folder written by `agentic-vla critic train`)")
        if path is not None:
            model, mean, std, config, summary = _load(Path(path))
        elif model is None or mean is None or std is None:
            raise ConfigError("a learned critic needs path=DIR (a folder written by `agentic-vla critic train`)")
        self.path = None if path is None else str(path)
        self.config = config or LearnedCriticConfig()
        self.model = model.eval()
        self.mean = np.asarray(mean, np.float32)
        self.std = np.asarray(std, np.float32)
        self.summary = summary
        self.matcher = PhraseMatcher(self._encode if self.config.use_text_encoder else None)
        self._rows: dict[tuple, list] = {}
        self._start: tuple[np.ndarray, np.ndarray] | None = None
        self._episode_key: tuple | None = None

    def __repr__(self) -> str:
        return f"LearnedProgressCritic(path={self.path!r}, hidden={self.config.hidden})"

    @staticmethod
    def _encode(texts: list[str]) -> np.ndarray:
        from agentic_vla.text_encoder import get_text_encoder
        return get_text_encoder().encode(texts)

    # ------------------------------------------------------------------ ProgressCritic
    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        proprio, poses = self._observation(context)
        self._start = (proprio.copy(), poses.copy())
        self._episode_key = (tuple(context.object_names), tuple(subgoals))

    def progress(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> np.ndarray:
        if self._start is None or self._episode_key != (tuple(context.object_names), tuple(subgoals)):
            logger.debug("learned critic: progress() before begin_episode(); taking this observation as the start")
            self.begin_episode(context, subgoals)
        proprio, poses = self._observation(context)
        rows = self._rows_for(context.object_names, subgoals)
        x = np.stack([features(proprio, poses, self._start[0], self._start[1], s.skill, r)
                      for s, r in zip(subgoals, rows)])
        return self.predict(x)

    # ------------------------------------------------------------------ helpers
    def predict(self, x: np.ndarray) -> np.ndarray:
        """Progress in [0, 1] for a batch of feature rows (N, FEATURE_DIM)."""
        torch = _torch()
        with torch.no_grad():
            logits = self.model(torch.from_numpy((np.asarray(x, np.float32) - self.mean) / self.std))
        return torch.sigmoid(logits).reshape(-1).double().numpy()

    def _rows_for(self, object_names: Sequence[str], subgoals: Sequence[SubGoal]) -> list:
        key = (tuple(object_names), tuple(subgoals))
        if key not in self._rows:
            rows = object_indices(subgoals, object_names, self.matcher)
            for s, (obj, _tgt) in zip(subgoals, rows):
                if obj is None:
                    logger.warning("learned critic: no object of the scene (%s) matches %r in sub-goal %r; it is "
                                   "scored from the arm alone", ", ".join(object_names), s.object, s.text)
            self._rows[key] = rows
        return self._rows[key]

    @staticmethod
    def _observation(context: CriticContext) -> tuple[np.ndarray, np.ndarray]:
        obs = context.obs
        if "proprio" not in obs or "object_poses" not in obs:
            raise ValueError("the learned critic reads obs['proprio'] and obs['object_poses'] (both observation "
                             f"modes provide them); this observation has only {sorted(obs)}")
        return np.asarray(obs["proprio"], np.float32), np.asarray(obs["object_poses"], np.float32)

    def save(self, directory: str | os.PathLike) -> Path:
        """Write ``model.safetensors`` (weights, feature mean/std) and ``config.json`` into ``directory``."""
        from safetensors.torch import save_file
        torch = _torch()
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        tensors = {f"model.{k}": v.detach().contiguous() for k, v in self.model.state_dict().items()}
        tensors["feature_mean"] = torch.from_numpy(self.mean.copy())
        tensors["feature_std"] = torch.from_numpy(self.std.copy())
        save_file(tensors, str(directory / WEIGHTS_FILE))
        meta = {"kind": "learned", "feature_version": FEATURE_VERSION, "feature_dim": FEATURE_DIM,
                "skills": list(SKILLS), "config": self.config.to_dict(),
                "training": asdict(self.summary) if self.summary is not None else None,
                "labels": "demo segments by gripper events and motion; VLAC-style normalised time within a segment"}
        (directory / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
        return directory


def _load(directory: Path):
    """(model, mean, std, config, summary) from a folder written by ``save``; ConfigError if unusable."""
    hint = "train one with `agentic-vla critic train --demos FILE.hdf5 --out DIR`"
    if not directory.is_dir():
        raise ConfigError(f"no learned critic at {directory}: the folder does not exist ({hint})")
    config_path, weights_path = directory / CONFIG_FILE, directory / WEIGHTS_FILE
    for p in (config_path, weights_path):
        if not p.is_file():
            raise ConfigError(f"learned critic folder {directory} has no {p.name} ({hint})")
    try:
        meta = json.loads(config_path.read_text())
        config = LearnedCriticConfig.from_dict(meta["config"])
        version, dim, skills = meta["feature_version"], meta["feature_dim"], meta["skills"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"learned critic {config_path} is corrupt or not a learned-critic config ({exc}); "
                          f"{hint}") from None
    if version != FEATURE_VERSION or dim != FEATURE_DIM or list(skills) != list(SKILLS):
        raise ConfigError(f"learned critic {directory} was trained on other features (version {version}, "
                          f"{dim} dims, skills {skills}); this code expects version {FEATURE_VERSION}, "
                          f"{FEATURE_DIM} dims: retrain it")
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as exc:
        raise ConfigError(f"learned critic weights {weights_path} cannot be read ({exc}); {hint}") from None
    model = _build_mlp(config.hidden)
    try:
        mean, std = tensors.pop("feature_mean").numpy(), tensors.pop("feature_std").numpy()
        model.load_state_dict({k.removeprefix("model."): v for k, v in tensors.items()})
    except (KeyError, RuntimeError) as exc:
        raise ConfigError(f"learned critic weights {weights_path} do not fit its config ({exc}); {hint}") from None
    if mean.shape != (FEATURE_DIM,) or std.shape != (FEATURE_DIM,) or not np.all(std > 0):
        raise ConfigError(f"learned critic weights {weights_path} hold a malformed feature normalisation; {hint}")
    training = meta.get("training")
    summary = TrainingSummary(**training) if isinstance(training, dict) else None
    return model, mean, std, config, summary


# --------------------------------------------------------------------------- training
def train_progress_critic(demos: Sequence, config: LearnedCriticConfig | None = None, *,
                          decomposer=None, subgoals: Mapping[str, Sequence[SubGoal]] | None = None,
                          progress: bool = False) -> LearnedProgressCritic:
    """Train a progress critic on successful demos (labels from the demos alone, see the module doc).

    Sub-goals per instruction come from ``subgoals`` (instruction -> list) where given, else from
    ``decomposer`` (default: the rule-based one), as ARS decomposes at adaptation time.
    """
    torch = _torch()
    config = config or LearnedCriticConfig()
    demos = list(demos)
    if not demos:
        raise ConfigError("train_progress_critic needs at least one demonstration")
    if decomposer is None and subgoals is None:
        from agentic_vla.decomposers import RuleBasedDecomposer
        decomposer = RuleBasedDecomposer()
    cache: dict[str, list[SubGoal]] = {}

    def subgoals_of(instruction: str) -> list[SubGoal]:
        if instruction not in cache:
            given = (subgoals or {}).get(instruction)
            found = list(given) if given is not None else (decomposer.decompose(instruction) if decomposer else None)
            if not found:
                raise ConfigError(f"no sub-goals for the demos' instruction {instruction!r}: pass subgoals= for it")
            cache[instruction] = found
        return cache[instruction]

    start = time.perf_counter()
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    matcher = PhraseMatcher(LearnedProgressCritic._encode if config.use_text_encoder else None)
    x, y, n_neg = _dataset(demos, subgoals_of, config, matcher, rng)
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    std = np.where(std < 1e-6, 1.0, std).astype(np.float32)  # constant features (e.g. no target) pass as is
    xs = torch.from_numpy((x - mean) / std)
    ys = torch.from_numpy(y)
    model = _build_mlp(config.hidden)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    loss_fn = torch.nn.BCEWithLogitsLoss()
    generator = torch.Generator().manual_seed(config.seed)
    recent: list[float] = []
    for step in range(config.train_steps):
        index = torch.randint(0, len(xs), (min(config.batch_size, len(xs)),), generator=generator)
        loss = loss_fn(model(xs[index]).reshape(-1), ys[index])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        recent = (recent + [loss.item()])[-50:]
        if progress and (step + 1) % 500 == 0:
            logger.info("learned critic: step %d/%d, loss %.4f", step + 1, config.train_steps, np.mean(recent))
    summary = TrainingSummary(tasks=sorted({d.task_name for d in demos}), n_demos=len(demos), n_samples=len(xs),
                              n_negatives=n_neg, final_loss=float(np.mean(recent)),
                              wall_time_s=round(time.perf_counter() - start, 2),
                              subgoals={k: [s.to_dict() for s in v] for k, v in cache.items()})
    return LearnedProgressCritic(model=model, mean=mean.astype(np.float32), std=std, config=config, summary=summary)
