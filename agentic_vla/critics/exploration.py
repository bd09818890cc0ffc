"""Exploration critics for Language-Guided Exploration: one spatial correction, in words, at a time.

During training rollouts an exploration critic looks at the scene every ``interval`` steps and
suggests ONE concrete correction for the current sub-goal ("move the gripper left toward the
milk", "lower the gripper before closing it", "open the drawer before grasping the bowl"); the
policy then acts on instruction + suggestion (see ``suggestion_probability`` for how often).

Direction convention (world frame, which is also the frame of the OSC_POSE action's dx dy dz):
the robot's base stands at -x and faces +x across the table, z points up, so

    forward = +x (away from the robot)   back  = -x
    left    = +y (the robot's left)      right = -y
    up      = +z                         down  = -z

i.e. left and right as seen from the robot. The agentview camera faces the robot from the far
side of the table, so the robot's left is the image's right (the VLM prompt says so). The gripper
command is the action's last entry: +1 closes, -1 opens.

A ``Suggestion`` carries its text and, where it names one, its intended direction as a (7,) unit
action-space hint (dx dy dz along the named axes, zero rotation, +-1 on the gripper), so that a
benchmark can check that the policy's actions move the suggested way.

Backends, built inside the environment worker from a picklable ``ExplorationConfig``:

* ``SceneCritic`` (kind ``"scene"``): privileged simulator state, a stand-in for a VLM;
* ``VLMExplorationCritic`` (kind ``"vlm"``): the rendered agentview frame and the paper's prompt
  sent to an OpenAI-compatible chat endpoint (Qwen3-VL served locally in the paper); its answer is
  validated and, when the server is down, slow or answers nonsense, or when there is no frame
  (lowdim mode), the scene critic answers instead, with a warning logged.

The phrases come from one small vocabulary (``motion_phrase``, ``grip_phrase``), which hindsight
relabelling (``agentic_vla.policy.relabel``) shares, so the policy is trained on the very
sentences it is shown at rollout time.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field, fields
from typing import Any, Protocol, Sequence, runtime_checkable

import numpy as np

from agentic_vla.clients import (
    ChatClient,
    ChatClientConfig,
    InvalidReplyError,
    ModelServerError,
    system_message,
    user_message,
)
from agentic_vla.critics.protocol import CriticContext
from agentic_vla.critics.state_progress import ARTICULATED, FALLBACK, StateProgressCritic
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal

logger = logging.getLogger("agentic_vla.critics")

EXPLORER_KINDS = ("scene", "vlm", "none")
# What LGE does with a base policy not trained to follow suggestions (ExplorationConfig.untrained_base).
UNTRAINED_BASE_ACTIONS = ("disable", "refuse", "allow")
_GERUNDS = {"grasp": "grasping", "lift": "lifting", "place": "placing", "push": "pushing"}
GRIP_CLOSE, GRIP_OPEN = 1.0, -1.0


# ---------------------------------------------------------------------- the suggestion vocabulary
# (negative word, positive word) per world axis x, y, z; see the convention above.
AXIS_WORDS = (("back", "forward"), ("right", "left"), ("down", "up"))
# Words a free-text suggestion may use for a direction (the VLM's answers are read with these).
_TEXT_DIRECTIONS = {
    "forward": (0, 1.0), "forwards": (0, 1.0), "back": (0, -1.0), "backward": (0, -1.0), "backwards": (0, -1.0),
    "left": (1, 1.0), "right": (1, -1.0),
    "up": (2, 1.0), "upward": (2, 1.0), "raise": (2, 1.0), "lift": (2, 1.0),
    "down": (2, -1.0), "downward": (2, -1.0), "lower": (2, -1.0),
}


@dataclass(frozen=True, eq=False)
class Suggestion:
    """One spatial correction: its text and, when it names one, its direction in action space."""

    text: str
    direction: np.ndarray | None = None  # (7,) unit hint: dx dy dz (world), 0 0 0, gripper (+1 close)
    subgoal_index: int | None = None  # the sub-goal it is about
    source: str = ""  # the critic that answered ("scene", "vlm", "scene (fallback)")


def action_hint(translation: np.ndarray | None = None, grip: float = 0.0) -> np.ndarray:
    """A (7,) unit action-space vector from a translation (3,) and a gripper command."""
    hint = np.zeros(7)
    if translation is not None:
        hint[:3] = translation
    hint[6] = grip
    norm = np.linalg.norm(hint)
    return hint / norm if norm > 0 else hint


def translation_words(delta: np.ndarray, secondary: float = 0.5) -> tuple[str, np.ndarray]:
    """The words for a translation and the unit 3-vector along the axes they name.

    The dominant axis is always named; a second one too when it is at least ``secondary`` times
    as large ("forward and left"), so that the text and the direction vector say the same thing.
    """
    delta = np.asarray(delta, dtype=np.float64)
    if not np.any(delta):
        raise ValueError("a zero translation has no direction to put in words")
    order = np.argsort(-np.abs(delta))
    named = [int(order[0])] + [int(a) for a in order[1:2] if abs(delta[a]) >= secondary * abs(delta[order[0]]) > 0]
    named.sort()  # a fixed word order: forward/back, then left/right, then up/down
    unit = np.zeros(3)
    unit[named] = np.sign(delta[named])
    words = " and ".join(AXIS_WORDS[a][int(delta[a] > 0)] for a in named)
    return words, unit / np.linalg.norm(unit)


def motion_phrase(delta: np.ndarray, thing: str, target: str = "", holding: bool = False) -> tuple[str, np.ndarray]:
    """(text, (7,) hint) for moving the gripper by ``delta`` toward ``thing``, or carrying ``thing``
    toward ``target`` when ``holding``. Pure vertical motions get their own verbs (lower, raise, lift)."""
    words, unit = translation_words(delta)
    if holding:
        if words == "up":
            text = f"lift the {thing} up"
        elif words == "down":
            text = f"lower the {thing} onto the {target}" if target else f"lower the {thing}"
        else:
            text = f"move the {thing} {words} toward the {target}" if target else f"move the {thing} {words}"
    elif words == "down":
        text = f"lower the gripper toward the {thing}"
    elif words == "up":
        text = f"raise the gripper above the {thing}"
    else:
        text = f"move the gripper {words} toward the {thing}"
    return text, action_hint(unit)


def grip_phrase(close: bool, thing: str) -> tuple[str, np.ndarray]:
    """(text, (7,) hint) for closing the gripper on ``thing`` or opening it to release ``thing``."""
    if close:
        return f"close the gripper on the {thing}", action_hint(grip=GRIP_CLOSE)
    return f"open the gripper to release the {thing}", action_hint(grip=GRIP_OPEN)


def direction_from_text(text: str) -> np.ndarray | None:
    """The (7,) hint a free-text suggestion's direction words name, or None when it names none.
    Gripper words count only with "gripper" ("open the drawer" is not a gripper command)."""
    words = re.findall(r"[a-z]+", text.lower())
    translation = np.zeros(3)
    for word in words:
        if word in _TEXT_DIRECTIONS:
            axis, sign = _TEXT_DIRECTIONS[word]
            translation[axis] = sign
    grip = 0.0
    if "gripper" in words:
        grip = GRIP_CLOSE if "close" in words else GRIP_OPEN if "open" in words else 0.0
    if not translation.any() and not grip:
        return None
    return action_hint(translation, grip)


# ---------------------------------------------------------------------- protocol and config
@runtime_checkable
class ExplorationCritic(Protocol):
    name: str  # shown in logs and the UI; a stand-in says so

    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        """Called once after each reset, before the first ``suggest`` of the episode."""

    def suggest(self, context: CriticContext, subgoals: Sequence[SubGoal],
                current_index: int | None) -> Suggestion | None:
        """One correction for the current sub-goal, or None when there is nothing useful to say.

        ``current_index`` is the first sub-goal not yet achieved according to the progress critic,
        ``len(subgoals)`` when all are, None when no progress critic runs (the critic then judges).
        """


def recent_reward(rewards: Sequence[float] | None, n_subgoals: int = 1) -> float | None:
    """R_bar = mean_i R_i / K: the mean reward (ARS, or whichever the run uses) of the previous
    iteration's rollouts per sub-goal, K the sub-goals the reward sums over (1 for the binary
    reward); None before the first iteration, which ``suggestion_probability`` counts as R_bar = 0."""
    if rewards is None or len(rewards) == 0:
        return None
    if isinstance(n_subgoals, bool) or not isinstance(n_subgoals, int) or n_subgoals < 1:
        raise ValueError(f"n_subgoals must be a positive integer, got {n_subgoals!r}")
    return float(np.mean(rewards)) / n_subgoals


def suggestion_probability(recent_reward: float | None, p_max: float = 0.8, lam: float = 0.5) -> float:
    """How likely the policy is to act on a suggestion (Language-Guided Exploration):

        p = p_max * exp(-lambda * R_bar)

    with R_bar the recent reward *per sub-goal*: the mean ARS reward of the previous iteration's
    rollouts divided by the run's K sub-goals (``recent_reward`` divides; K = 1 for
    the binary reward), None before the first iteration, which counts as R_bar = 0. An ARS reward
    sums over the K sub-goals, so undivided a few sub-goals' progress would push p to near zero
    after one iteration. A policy that already earns reward is guided less. The paper's p_max = 0.8,
    lambda = 0.5.
    Every ``interval`` steps of a training rollout (the first at step 0), the exploration critic
    is queried with probability p and its suggestion conditions the policy until the next query.
    """
    r_bar = 0.0 if recent_reward is None else float(recent_reward)
    if not math.isfinite(r_bar):
        raise ValueError(f"the recent reward must be a finite number, got {recent_reward!r}")
    return float(np.clip(p_max * math.exp(-lam * r_bar), 0.0, 1.0))


@dataclass
class ExplorationConfig:
    """A picklable recipe for an exploration critic and its schedule.

    ``options`` are ``SceneCriticConfig`` fields (the VLM's fallback uses them too); ``client``
    configures the VLM's chat endpoint (kind "vlm" only; keep its ``timeout_s`` short, a few
    seconds: the query blocks one environment worker).

    ``untrained_base``: what to do when the policy was not trained to follow suggestions
    (``agentic_vla.policy.protocol.follows_suggestions``; its suggestion input is then untrained,
    so every suggestion shifts it alike): "disable" (LGE off for the run, one warning, and the run
    says why), "refuse" (a ConfigError) or "allow" (act on them anyway). See ``tasks.explore.lge_explorer``.
    """

    kind: str = "scene"  # "scene" | "vlm" | "none"
    p_max: float = 0.8
    lam: float = 0.5
    interval: int = 50  # env steps between queries; the first is at step 0
    # env steps a suggestion acted on stays in force before the policy is back on the instruction
    # alone; None: until the next query (a suggestion is trained for the next chunk, docs/lge.md)
    hold: int | None = None
    # progress at which a sub-goal counts as done; an adapt run derives it from its
    # RewardConfig.success_threshold (flows/adapt_config.py), this default serves standalone use
    achieved_threshold: float = 0.9
    client: ChatClientConfig | None = None
    options: dict[str, Any] = field(default_factory=dict)
    untrained_base: str = "disable"  # "disable" | "refuse" | "allow"

    def __post_init__(self) -> None:
        if self.kind not in EXPLORER_KINDS:
            raise ConfigError(f"ExplorationConfig.kind must be one of {', '.join(EXPLORER_KINDS)}, got {self.kind!r}")
        if self.untrained_base not in UNTRAINED_BASE_ACTIONS:
            raise ConfigError(f"ExplorationConfig.untrained_base must be one of {', '.join(UNTRAINED_BASE_ACTIONS)}, "
                              f"got {self.untrained_base!r}")
        if not 0.0 <= self.p_max <= 1.0:
            raise ConfigError(f"ExplorationConfig.p_max is a probability, in [0, 1]; got {self.p_max}")
        if not (isinstance(self.lam, (int, float)) and self.lam >= 0):
            raise ConfigError(f"ExplorationConfig.lam must be non-negative, got {self.lam!r}")
        if not isinstance(self.interval, int) or self.interval < 1:
            raise ConfigError(f"ExplorationConfig.interval must be a positive number of steps, got {self.interval!r}")
        if self.hold is not None and (not isinstance(self.hold, int) or isinstance(self.hold, bool) or self.hold < 1):
            raise ConfigError(f"ExplorationConfig.hold must be a positive number of steps or None (until the next "
                              f"query), got {self.hold!r}")
        if not 0.0 < self.achieved_threshold <= 1.0:
            raise ConfigError(f"ExplorationConfig.achieved_threshold must lie in (0, 1], got {self.achieved_threshold}")
        if self.kind == "vlm" and self.client is None:
            raise ConfigError("ExplorationConfig(kind='vlm') needs client=ChatClientConfig(base_url=..., model=...)")
        if not isinstance(self.options, dict):
            raise ConfigError(f"ExplorationConfig.options must be a dict of keyword arguments, got {self.options!r}")
        unknown = sorted(set(self.options) - {f.name for f in fields(SceneCriticConfig)})
        if unknown:
            raise ConfigError(f"unknown scene-critic option(s) {unknown}; known: "
                              f"{sorted(f.name for f in fields(SceneCriticConfig))}")
        SceneCriticConfig(**self.options)  # invalid values fail here, not later in a worker

    def probability(self, recent_reward: float | None) -> float:
        return suggestion_probability(recent_reward, self.p_max, self.lam)


def make_explorer(config: ExplorationConfig) -> ExplorationCritic | None:
    """Build the critic a config describes (in whichever process calls this); None for kind "none"."""
    if config.kind == "none":
        return None
    scene = SceneCritic(config.achieved_threshold, **config.options)
    if config.kind == "scene":
        return scene
    return VLMExplorationCritic(ChatClient(config.client), fallback=scene)


class SuggestionSchedule:
    """When one episode queries its critic, and whether it acts on the query: at steps 0,
    interval, 2 * interval, ..., each time with probability p (drawn before the query, so that an
    expensive critic is only asked when its answer will be used)."""

    def __init__(self, probability: float, interval: int, rng: np.random.Generator) -> None:
        self.probability = probability
        self.interval = interval
        self.rng = rng

    def due(self, step: int) -> bool:
        return step % self.interval == 0

    def draw(self) -> bool:
        return bool(self.rng.random() < self.probability)


# ---------------------------------------------------------------------- scene critic
@dataclass(frozen=True)
class SceneCriticConfig:
    align_tolerance: float = 0.02  # m, horizontal: the gripper (or held object) is over its goal
    height_tolerance: float = 0.015  # m, vertical: the gripper is at the grasp height
    open_width: float = 0.06  # m between the fingers at or above which the gripper counts as open
    carry_clearance: float = 0.05  # m a held object must be above its target before moving across
    release_height: float = 0.06  # m above the target at which a held object is let go
    use_text_encoder: bool = True  # phrase grounding tie-breaks, as in the state critic

    def __post_init__(self) -> None:
        for name in ("align_tolerance", "height_tolerance", "open_width", "carry_clearance", "release_height"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"SceneCriticConfig.{name} must be a positive distance, got {getattr(self, name)}")


class SceneCritic:
    """Exploration critic from privileged simulator state: a stand-in for a VLM.

    It grounds sub-goals with the state critic's phrase resolution, takes the current sub-goal
    (given, or the first whose state-critic progress is below ``achieved_threshold``), compares the
    gripper with the object (or the held object with its target) in the world frame, and says the
    one thing that matters most now, in this order: get over it horizontally, open the fingers
    before descending, descend, close on it; once held: lift, carry over the target, lower, release.
    A gripper that heads for a later sub-goal's object first is told the order instead.
    """

    name = "scene (privileged simulator state; stand-in for a VLM)"

    def __init__(self, achieved_threshold: float = 0.9, **options) -> None:
        self.config = SceneCriticConfig(**options)
        self.achieved_threshold = achieved_threshold
        self.state = StateProgressCritic(use_text_encoder=self.config.use_text_encoder)

    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        self.state.begin_episode(context, subgoals)

    def suggest(self, context: CriticContext, subgoals: Sequence[SubGoal],
                current_index: int | None) -> Suggestion | None:
        if not subgoals:
            return None
        env = StateProgressCritic._env(context)
        if current_index is None:
            current_index = self.current_subgoal(context, subgoals)
        if current_index >= len(subgoals):
            return None
        resolutions = self.state.resolve(env, subgoals)
        r = resolutions[current_index]
        if r.scorer == FALLBACK:
            return None  # not grounded in this scene: nothing concrete to say
        answer = self._order(env, resolutions, current_index) or self._advise(env, r)
        if answer is None:
            return None
        return Suggestion(answer[0], answer[1], current_index, "scene")

    def current_subgoal(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> int:
        """The first sub-goal the state critic scores below ``achieved_threshold`` now (K: all done)."""
        pending = np.flatnonzero(self.state.progress(context, subgoals) < self.achieved_threshold)
        return int(pending[0]) if len(pending) else len(subgoals)

    def _order(self, env, resolutions, index: int) -> tuple[str, np.ndarray] | None:
        """While the current sub-goal is about a thing the gripper only goes to (reach it, open
        it...), a gripper nearer to what a later sub-goal handles is working out of order: say so,
        naming the purpose of the current thing ("open the drawer before grasping the bowl")."""
        current = resolutions[index]
        if current.scorer not in ("reach", *ARTICULATED):
            return None
        same = [r for r in resolutions[index:] if r.object == current.object]
        purpose = next((r for r in same if r.scorer != "reach"), current)
        later = next((r for r in resolutions[index:] if r.object != current.object and r.scorer in _GERUNDS), None)
        if later is None:
            return None
        eef = env.privileged.eef_pos()
        to_current = self._where(env, current.object) - eef
        if np.linalg.norm(self._where(env, later.object) - eef) >= np.linalg.norm(to_current):
            return None
        _, unit = translation_words(to_current)
        verb = purpose.subgoal.skill.replace("_", " ")
        return (f"{verb} the {purpose.subgoal.object} before {_GERUNDS[later.scorer]} the {later.subgoal.object}",
                action_hint(unit))

    def _advise(self, env, r) -> tuple[str, np.ndarray] | None:
        priv = env.privileged
        subgoal = r.subgoal
        if r.scorer in ARTICULATED:
            # Go to the fixture; how to work its handle is beyond a one-line correction.
            to_fixture = self._where(env, r.object) - priv.eef_pos()
            if np.linalg.norm(to_fixture) <= self.config.align_tolerance:
                return None
            return motion_phrase(to_fixture, subgoal.object)
        if r.scorer == "reach":
            return self._approach(env, r.object, subgoal.object, grasp=False)
        if r.scorer == "push":
            if r.target is None:
                return None
            delta = self.state._target_position(env, priv, r) - priv.object_pos(r.object)
            delta[2] = 0.0
            words, unit = translation_words(delta)
            return f"push the {subgoal.object} {words} toward the {subgoal.target}", action_hint(unit)
        if not priv.is_grasped(r.object):
            return self._approach(env, r.object, subgoal.object, grasp=True)
        if r.scorer == "grasp":
            return None  # held: done (the progress check that would say so has not run yet)
        if r.scorer == "lift":
            return motion_phrase(np.array([0.0, 0.0, 1.0]), subgoal.object, holding=True)
        return self._carry(env, priv, r)

    def _where(self, env, key: str) -> np.ndarray:
        """World position of a grounded entity: an object's body or a LIBERO region's site."""
        return self.state._position(env.privileged, key, self.state._scene(env).entities[key].is_region)

    def _approach(self, env, key: str, thing: str, grasp: bool) -> tuple[str, np.ndarray] | None:
        c = self.config
        priv = env.privileged
        delta = self._where(env, key) - priv.eef_pos()
        if np.linalg.norm(delta[:2]) > c.align_tolerance:
            return motion_phrase(np.array([delta[0], delta[1], 0.0]), thing)
        fingers = priv.gripper_qpos()
        is_open = float(abs(fingers[0] - fingers[-1])) >= c.open_width
        if grasp and delta[2] < -c.height_tolerance and not is_open:
            return "open the gripper before lowering it", action_hint(grip=GRIP_OPEN)
        if abs(delta[2]) > c.height_tolerance:
            return motion_phrase(np.array([0.0, 0.0, delta[2]]), thing)
        if not grasp:
            return None
        if is_open:
            return grip_phrase(True, thing)
        return "open the gripper before closing it again", action_hint(grip=GRIP_OPEN)

    def _carry(self, env, priv, r) -> tuple[str, np.ndarray] | None:
        c = self.config
        if r.target is None:
            return None
        # A target the task's goal supplied (the sub-goal named none) is called by its scene label.
        thing, target = r.subgoal.object, r.subgoal.target or self.state._scene(env).entities[r.target].label
        obj, goal = priv.object_pos(r.object), self.state._target_position(env, priv, r)
        delta = goal - obj
        if np.linalg.norm(delta[:2]) > c.align_tolerance:
            if -delta[2] < c.carry_clearance:
                return motion_phrase(np.array([0.0, 0.0, 1.0]), thing, holding=True)
            return motion_phrase(np.array([delta[0], delta[1], 0.0]), thing, target, holding=True)
        if -delta[2] > c.release_height:
            return motion_phrase(np.array([0.0, 0.0, -1.0]), thing, target, holding=True)
        return grip_phrase(False, thing)


# ---------------------------------------------------------------------- VLM backend
SYSTEM_PROMPT = """\
You guide a robot arm with a parallel-jaw gripper at a tabletop, watching it through the camera image
you are given. Given the task and the current sub-goal, suggest ONE spatial correction that helps the
robot make progress on that sub-goal right now.
Directions are as seen from the robot, which stands on the far side of the table facing the camera:
the robot's left is the image's right, forward is away from the robot (toward the camera), up is up.
Answer with JSON only: {"suggestion": "<one short imperative sentence>"}, at most 20 words, for example
"move the gripper left toward the milk", "lower the gripper before closing it",
"open the drawer before grasping the bowl". Answer {"suggestion": null} if nothing needs correcting."""

MAX_WORDS = 20


def build_messages(instruction: str, subgoal: SubGoal, frame: np.ndarray) -> list[dict]:
    prompt = (f"Task: {instruction}\nCurrent sub-goal: {subgoal.text}\n"
              "Suggest one spatial correction for the current sub-goal.")
    return [system_message(SYSTEM_PROMPT), user_message(prompt, [frame])]


def parse_suggestion(data: Any) -> str | None:
    """The model's JSON as a suggestion sentence (None: "nothing to correct"), or InvalidReplyError."""
    if not isinstance(data, dict) or "suggestion" not in data:
        raise InvalidReplyError(f"the model answered {type(data).__name__} {str(data)[:80]!r}, "
                                'not {"suggestion": "..."}')
    text = data["suggestion"]
    if text is None:
        return None
    if not isinstance(text, str):
        raise InvalidReplyError(f"the suggestion must be a sentence, got {type(text).__name__}")
    text = " ".join(text.split()).rstrip(".")
    words = re.findall(r"[A-Za-z]+", text)
    if not 2 <= len(text.split()) <= MAX_WORDS or len(words) < 2:
        raise InvalidReplyError(f"the suggestion {text[:80]!r} is not one short sentence (2-{MAX_WORDS} words)")
    if re.search(r"[.!?;]\s|\n|[{}<>\[\]]", text):
        raise InvalidReplyError(f"the suggestion {text[:80]!r} is more than one plain sentence")
    return text


class VLMExplorationCritic:
    """Exploration critic backend (b): a VLM behind an OpenAI-compatible endpoint, looking at the
    agentview frame. Falls back to ``fallback`` (the scene critic) with a logged warning, as the
    LLM decomposer does; ``last_source`` says which answered."""

    name = "vlm"

    def __init__(self, client: ChatClient, fallback: SceneCritic | None = None) -> None:
        self.client = client
        self.fallback = fallback  # None: raise ModelServerError instead of falling back
        self.last_source = self.name
        self._warned_no_frame = False

    def __repr__(self) -> str:
        return f"VLMExplorationCritic({self.client!r}, fallback={self.fallback!r})"

    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        if self.fallback is not None:
            self.fallback.begin_episode(context, subgoals)

    def suggest(self, context: CriticContext, subgoals: Sequence[SubGoal],
                current_index: int | None) -> Suggestion | None:
        frame = context.obs.get("agentview_image")
        try:
            if frame is None:
                raise ModelServerError("the VLM needs the agentview frame, and this episode runs in lowdim mode "
                                       "(EnvConfig(obs_mode='camera') renders it)")
            index = self._index(context, subgoals, current_index)
            if index is None:
                return None
            text = parse_suggestion(self.client.chat_json(build_messages(context.instruction, subgoals[index],
                                                                         frame)))
        except Exception as exc:  # any failure of the backend, not only the expected ones, takes the fallback
            # Whatever the message quotes from the server's answer passes the client's redaction of its key.
            if not isinstance(exc, ModelServerError):
                exc = ModelServerError(f"the VLM exploration critic failed: {type(exc).__name__}: {str(exc)[:200]}")
            exc = type(exc)(getattr(self.client, "redact", str)(str(exc)), exc.retryable)
            if self.fallback is None:
                raise exc from None
            if frame is not None or not self._warned_no_frame:  # a missing frame is said once, not per query
                logger.warning("VLM exploration critic: %s; using the %s instead", exc, self.fallback.name)
                self._warned_no_frame |= frame is None
            self.last_source = f"{self.fallback.name} (fallback)"
            found = self.fallback.suggest(context, subgoals, current_index)
            return None if found is None else Suggestion(found.text, found.direction, found.subgoal_index,
                                                         "scene (fallback)")
        self.last_source = self.name
        return None if text is None else Suggestion(text, direction_from_text(text), index, self.name)

    def _index(self, context, subgoals, current_index) -> int | None:
        if current_index is None:
            # No progress critic runs: the scene critic's judgement of what is done stands in
            # (without one, the VLM is asked about the first sub-goal).
            current_index = self.fallback.current_subgoal(context, subgoals) if self.fallback else 0
        return current_index if current_index < len(subgoals) else None
