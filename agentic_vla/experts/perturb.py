"""Perturbed expert demonstrations: diverse, corrective motion for learning to follow suggestions.

Plain scripted-expert demos barely move sideways, so hindsight relabelling
(``agentic_vla.policy.relabel``) seldom says "left" or "right" and, where it does, the suggestion
only repeats what the state already implies: a policy trained on them ignores its suggestion.
``PerturbedExpert`` wraps any ``ScriptedExpert`` (``agentic_vla.experts.base``) and interrupts it:

* **detours**: now and then (``detour_rate`` per step, and with ``start_detour`` probability at
  the first step) the expert is paused and the arm moves for a few steps along one of the six
  world axes (forward +x, left +y, up +z and their opposites), the direction drawn at random. The
  recorded action is the detour's, so its relabelled suggestion names the direction it moved, and
  the same kind of state gets different suggestions with matching motion: the suggestion, not the
  state, explains the action. Afterwards the expert resumes from wherever the arm now is, so the
  demo also holds its correction back. Detours are listed per episode (``Detour``) so that
  relabelling can name them exactly and training can keep samples without a suggestion from
  learning an arbitrary detour.
* **DART noise** (``action_noise``): Gaussian noise is added to the executed translation while the
  expert's own (corrective) action is recorded, so the demo visits states off the expert's path.
* **counterfactual branches** (``branches``): from a few states of a successful episode (restored
  exactly), the arm is moved ``branch_steps`` steps along *each* direction in turn and each branch
  is recorded as a short segment (``counterfactual_branches``). The same state then appears with
  six suggestions and six matching motions, which only a policy that reads its suggestion can fit.
  Segments are not episodes (they do not end in success); they are stored apart from the demos.

The gripper command is held through a detour and detours never start within ``settle_steps`` of a
gripper change (a detour during a grasp would drop the object). Perturbed episodes are still real
expert episodes: the environment's own success check decides, and collection keeps only the
successful ones (``tasks.collect.collect_demos(..., perturbation=...)``).

    expert = PerturbedExpert(expert_for("robosuite/lift"), PerturbationConfig(), seed=3)
    episode, detours = run_perturbed_episode(env, expert, init_state_index=3)
    demo = perturbed_demo(episode, detours, expert.config)   # demo.attrs["detours"]: JSON
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, fields

import numpy as np

from agentic_vla.data.demo import Demo
from agentic_vla.errors import ConfigError
from agentic_vla.experts.base import ExpertEpisode, ScriptedExpert, run_expert_episode

# World-frame unit vectors of the scene critic's direction words (agentic_vla.critics.exploration).
DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "forward": (1.0, 0.0, 0.0), "back": (-1.0, 0.0, 0.0),
    "left": (0.0, 1.0, 0.0), "right": (0.0, -1.0, 0.0),
    "up": (0.0, 0.0, 1.0), "down": (0.0, 0.0, -1.0),
}
OPEN = -1.0  # every scripted expert starts with the gripper open


@dataclass(frozen=True)
class PerturbationConfig:
    """How a scripted expert is perturbed. Defaults measured on robosuite/lift (docs/lge.md)."""

    detour_rate: float = 0.06  # chance per step (outside a detour) that a detour starts
    start_detour: float = 0.5  # chance that the episode begins with a detour (diverse start poses)
    detour_steps: tuple[int, int] = (6, 12)  # inclusive range of a detour's length
    detour_speed: tuple[float, float] = (0.5, 0.8)  # translation action along the axis (1 ~ 12.5 mm/step)
    directions: tuple[str, ...] = tuple(DIRECTIONS)
    max_detours: int = 4  # per episode, so that the expert still finishes within the task's horizon
    settle_steps: int = 10  # no detour within this many steps of a gripper command change
    action_noise: float = 0.0  # DART: std of the noise on the executed translation (recorded: the expert's)
    branches: int = 0  # counterfactual branch points per successful episode (each: one segment per direction)
    branch_steps: int = 8  # length of a branch segment (one action chunk)

    def __post_init__(self) -> None:
        object.__setattr__(self, "detour_steps", tuple(int(s) for s in self.detour_steps))
        object.__setattr__(self, "detour_speed", tuple(float(s) for s in self.detour_speed))
        object.__setattr__(self, "directions", tuple(self.directions))
        for name in ("detour_rate", "start_detour"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"PerturbationConfig.{name} is a probability, in [0, 1]; got {getattr(self, name)}")
        lo, hi = self.detour_steps if len(self.detour_steps) == 2 else (0, -1)
        if not 1 <= lo <= hi:
            raise ConfigError(f"PerturbationConfig.detour_steps must be (min, max) with 1 <= min <= max, "
                              f"got {self.detour_steps}")
        lo, hi = self.detour_speed if len(self.detour_speed) == 2 else (0.0, -1.0)
        if not 0.0 < lo <= hi <= 1.0:
            raise ConfigError(f"PerturbationConfig.detour_speed must be (min, max) within (0, 1], "
                              f"got {self.detour_speed}")
        unknown = sorted(set(self.directions) - set(DIRECTIONS))
        if unknown or not self.directions:
            raise ConfigError(f"PerturbationConfig.directions must be a non-empty subset of {list(DIRECTIONS)}, "
                              f"got {list(self.directions)}")
        if self.max_detours < 0 or self.settle_steps < 0 or self.branches < 0:
            raise ConfigError("PerturbationConfig.max_detours, settle_steps and branches must be non-negative")
        if self.branch_steps < 1:
            raise ConfigError(f"PerturbationConfig.branch_steps must be positive, got {self.branch_steps}")
        if not 0.0 <= self.action_noise <= 1.0:
            raise ConfigError(f"PerturbationConfig.action_noise is an action std, in [0, 1]; got {self.action_noise}")

    def to_dict(self) -> dict:
        data = asdict(self)
        return {**data, "detour_steps": list(self.detour_steps), "detour_speed": list(self.detour_speed),
                "directions": list(self.directions)}

    @classmethod
    def from_dict(cls, data: dict | None) -> "PerturbationConfig":
        data = dict(data or {})
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"Unknown PerturbationConfig field(s) {unknown}; known fields: {sorted(known)}")
        return cls(**data)

    @property
    def tag(self) -> str:
        """A short stable id of these settings (demo files of different settings must not mix)."""
        return hashlib.sha1(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()[:8]


@dataclass(frozen=True)
class Detour:
    start: int  # first step of the detour
    steps: int
    direction: str  # a key of DIRECTIONS

    @property
    def stop(self) -> int:
        return self.start + self.steps


class PerturbedExpert(ScriptedExpert):
    """Wraps an expert and interrupts it with detours (and, optionally, DART noise).

    ``act`` returns the action to execute; ``label`` is the action to record for that step (the
    detour's, or the expert's own when only noise was added). ``detours`` lists this episode's.
    """

    def __init__(self, expert: ScriptedExpert, config: PerturbationConfig | None = None, seed: int = 0) -> None:
        if expert is None:
            raise ConfigError("PerturbedExpert needs an expert; this task has none (expert_for returned None)")
        self.expert = expert
        self.config = config or PerturbationConfig()
        self.rng = np.random.default_rng(seed)
        self.detours: list[Detour] = []
        self.label: np.ndarray | None = None
        self.phase = "idle"

    def reset(self, env, obs: dict) -> None:
        self.expert.reset(env, obs)
        self.detours, self.label = [], None
        self._t = 0
        self._left = 0  # steps left in the current detour
        self._velocity = np.zeros(3)
        self._grip = OPEN
        self._since_grip_change = self.config.settle_steps  # the start counts as settled
        if self.rng.random() < self.config.start_detour:
            self._begin_detour()
        self.phase = self.expert.phase if not self._left else self.phase

    def _begin_detour(self) -> None:
        c = self.config
        direction = c.directions[int(self.rng.integers(len(c.directions)))]
        steps = int(self.rng.integers(c.detour_steps[0], c.detour_steps[1] + 1))
        speed = float(self.rng.uniform(*c.detour_speed))
        self._velocity = speed * np.asarray(DIRECTIONS[direction])
        self._left = steps
        self.detours.append(Detour(self._t, steps, direction))
        self.phase = f"detour {direction}"

    def act(self, env, obs: dict) -> np.ndarray:
        c = self.config
        if (not self._left and len(self.detours) < c.max_detours and self._since_grip_change >= c.settle_steps
                and self.rng.random() < c.detour_rate):
            self._begin_detour()
        if self._left:
            # The expert is paused (its phase clocks do not run) and resumes from where the arm ends up.
            action = np.zeros(7, dtype=np.float32)
            action[:3] = self._velocity
            action[6] = self._grip
            self._left -= 1
            self.label = action
            executed = action
        else:
            action = np.clip(np.asarray(self.expert.act(env, obs), dtype=np.float32), -1.0, 1.0)
            self.phase = self.expert.phase
            grip = float(np.sign(action[6])) or self._grip
            self._since_grip_change = 0 if grip != self._grip else self._since_grip_change + 1
            self._grip = grip
            self.label = action
            executed = action.copy()
            if c.action_noise > 0:
                executed[:3] = np.clip(executed[:3] + self.rng.normal(0.0, c.action_noise, 3), -1.0, 1.0)
        self._t += 1
        return executed


def run_perturbed_episode(env, expert: PerturbedExpert, init_state_index: int | None = None,
                          record: bool = True) -> tuple[ExpertEpisode, list[Detour]]:
    """``run_expert_episode`` for a perturbed expert: executes ``act``'s action, records ``label``.

    Success is the environment's own check, as for any expert episode; the episode stops on the
    step it becomes true.
    """
    episode = run_expert_episode(env, expert, init_state_index, record=record)
    # A detour cut short by the episode's end lasted only as long as the episode.
    detours = [Detour(d.start, min(d.steps, episode.steps - d.start), d.direction)
               for d in expert.detours if d.start < episode.steps]
    return episode, detours


def perturbed_demo(episode: ExpertEpisode, detours: list[Detour], config: PerturbationConfig) -> Demo:
    """The successful episode as a ``Demo`` whose attrs list its detours and the settings (JSON
    strings, so they round-trip through the HDF5 attributes)."""
    demo = episode.to_demo()
    demo.attrs["detours"] = json.dumps([[d.start, d.steps, d.direction] for d in detours])
    demo.attrs["perturbation"] = json.dumps(config.to_dict())
    demo.attrs["source"] = "perturbed_scripted_expert"
    return demo


def demo_detours(demo: Demo) -> list[Detour]:
    """The detours a perturbed demo records (none for a plain one)."""
    raw = demo.attrs.get("detours")
    if not raw:
        return []
    try:
        return [Detour(int(s), int(n), str(d)) for s, n, d in json.loads(raw)]
    except (ValueError, TypeError) as exc:
        raise ValueError(f"demo of {demo.task_name}: attrs['detours'] is not a JSON list of "
                         f"[start, steps, direction]: {str(raw)[:80]!r}") from exc


def counterfactual_branches(env, episode: ExpertEpisode, config: PerturbationConfig,
                            rng: np.random.Generator) -> list[Demo]:
    """Short recorded segments that leave ``config.branches`` states of a recorded episode along
    each of ``config.directions`` (speed: the middle of ``detour_speed``, the gripper command held
    as it was). Each segment is a ``Demo`` whose every step is a detour (``attrs["detours"]``), so
    training learns it only with its suggestion; ``attrs["branch_of"]`` / ``["branch_step"]`` say
    where it starts. The environment is left wherever the last segment ended."""
    if config.branches == 0 or not episode.states:
        return []
    T = len(episode.states)
    points = sorted(rng.choice(T, size=min(config.branches, T), replace=False).tolist())
    speed = float(np.mean(config.detour_speed))
    segments = []
    for t in points:
        grip = float(np.sign(episode.actions[t - 1][6])) if t > 0 else OPEN
        for direction in config.directions:
            obs, _ = env.reset(init_state=episode.states[t])  # exact restore (controller refreshed), no settling
            action = np.zeros(7, dtype=np.float32)
            action[:3] = speed * np.asarray(DIRECTIONS[direction])
            action[6] = grip or OPEN
            observations, states = [], []
            for _ in range(config.branch_steps):
                observations.append(obs)
                states.append(env.get_state())
                obs, _reward, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    break
            n = len(observations)
            segments.append(Demo(
                task_name=episode.task_name, instruction=episode.instruction,
                actions=np.repeat(action[None], n, axis=0),
                obs={k: np.stack([o[k] for o in observations]) for k in observations[0]},
                object_names=list(episode.object_names),
                rewards=np.zeros(n, dtype=np.float32), dones=np.zeros(n, dtype=np.int64), states=np.stack(states),
                attrs={"detours": json.dumps([[0, n, direction]]), "source": "counterfactual_branch",
                       "branch_of": -1 if episode.init_state_index is None else int(episode.init_state_index),
                       "branch_step": int(t)},
            ))
    return segments
