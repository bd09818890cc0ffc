"""``StateProgressCritic``: sub-goal progress from privileged simulator state, a stand-in for VLAC.

The paper scores sub-goals with VLAC, a learned vision-language progress critic. This embedded
critic computes the same quantity, p_k in [0, 1], from ground truth (``env.privileged``) so that
ARS runs offline; its signal is exact where VLAC's is noisy (the learned critic covers that case).

Every sub-goal has a *done* condition, the task's own predicate wherever the task defines one,
and a *shaping* term in [0, 1] that measures the way there:

    p = 1 if done, else (1 - w) * shaping,    w = ``done_weight`` (0.2)

so p stays at or below 1 - w = 0.8 until the condition holds: with any achievement threshold above
that (ARS counts p >= 0.9), a sub-goal is achieved exactly when its condition says so, never at
90% of the way to it. Per skill (distances in metres; "start" is the value at ``begin_episode``):

* reach: done when the gripper site is within ``reach_tolerance`` of the object's collision boxes
  (a drawer's: the boxes of the drawer body its slide joint moves; sites and fixed points: the
  point itself) or the gripper touches them (a knob pushed by a finger, a drawer pushed shut);
  shaping 1 - (d - tol) / (d_start - tol), clipped; 1 when the episode starts within tol.
* grasp: 1 while robosuite's grasp check holds (both finger pads touch the object), else 0.
* lift, while the object is grasped (0 otherwise): done above the height the task calls lifted
  where the task defines one (robosuite's Lift success and Stack's lift stage: the cube's centre
  0.04 m above the table top, which is ~0.02 m of rise), else ``lift_height`` above the start;
  shaping is the rise over the rise needed.
* place: done when the simulator's own check holds (LIBERO's BDDL ``on``/``in`` predicate for the
  pair; robosuite's task success for its own placement: bin compartments, pegs, Stack's cubes),
  otherwise when the released object touches the target; shaping is the reach formula on the
  object-to-target distance in the horizontal plane (tol = ``place_tolerance``: LIBERO's ``on``
  needs < 3 cm).
* push: as place, done by the predicate or, with no check, within ``place_tolerance``; with no
  target, shaping and done from the horizontal displacement against ``push_distance``.
* open / close, turn_on / turn_off: shaping is where the joint lies between its closed (off) and
  open (on) thresholds, LIBERO's own (drawers: slide joints ``<cabinet>_{top,middle,bottom}_level``,
  closed above 0.0, open below -0.14; microwave door; stove knob ``flat_stove_1_button``, on from
  0.5 rad) or robosuite's Door hinge (open above 0.3 rad); close and turn_off are one minus that.
  Done is LIBERO's predicate (``open``, ``close``, ``turnon``, ``turnoff``) on the fixture or
  drawer (its drawers count as closed only past 0.0, so a drawer resting at 0.0 is not), else
  the joint strictly past its threshold, as robosuite's Door success compares. When a phrase
  names a fixture with several joints and no word picks one (a cabinet, no "top"/"middle"), open
  takes the most open and close the least closed of them, as LIBERO's predicates do (open: any
  joint; close: all).

Phrases are resolved once per task and sub-goal (``agentic_vla.critics.matching``) against the
scene's objects plus, for LIBERO, the regions its goal names and those of its fixtures (drawers,
a stove's cook region, the top of a cabinet). A sub-goal that cannot be grounded (no entity
matches, a skill the entity does not afford) is scored by the task's own success check, with a
warning logged once: ARS then degrades to the binary reward for that sub-goal rather than failing
the rollout.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np

from agentic_vla.critics.matching import Candidate, Match, PhraseMatcher, content_words
from agentic_vla.critics.protocol import CriticContext
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal

logger = logging.getLogger(__name__)

FALLBACK = "task_success"
ARTICULATED = ("open", "close", "turn_on", "turn_off")
# Sub-goal skill -> (LIBERO articulation ranges for "done", for "undone").
_LIBERO_RANGES = {
    "open": ("default_open_ranges", "default_close_ranges"),
    "close": ("default_open_ranges", "default_close_ranges"),
    "turn_on": ("default_turnon_ranges", "default_turnoff_ranges"),
    "turn_off": ("default_turnon_ranges", "default_turnoff_ranges"),
}
# robosuite's articulated objects: joint -> (closed, open) thresholds. Door success: hinge > 0.3 rad.
ROBOSUITE_JOINTS = {"Door_hinge": (0.0, 0.3)}
# robosuite tasks whose code says when an object is lifted: env name -> (object, metres of its
# centre above the table top). Lift's success and Stack's lift stage (``staged_rewards``).
ROBOSUITE_LIFTED = {"Lift": ("cube", 0.04), "Stack": ("cubeA", 0.04)}
# robosuite placements between two bodies that the task's success decides (Stack: the red cube
# lifted, touching the green one and let go); bins and pegs are fixed points, decided by it anyway.
ROBOSUITE_PLACEMENTS = {"Stack": ("cubeA", "cubeB")}
# LIBERO's predicate for each articulation skill.
_LIBERO_PREDICATES = {"open": "open", "close": "close", "turn_on": "turnon", "turn_off": "turnoff"}
# LIBERO object categories that instructions call by another name.
NAME_ALIASES = {
    "porcelain_mug": ("white mug",),
    "white_yellow_mug": ("yellow and white mug",),
    "chefmate_8_frypan": ("frying pan", "pan"),
}
# Words of LIBERO region names that say nothing about which thing is meant.
_REGION_NOISE = frozenset({"region", "contain", "side", "main", "table", "living", "room", "kitchen", "study"})
_MJ_SLIDE, _MJ_HINGE = 2, 3


@dataclass(frozen=True)
class StateCriticConfig:
    reach_tolerance: float = 0.01  # m from the object's surface that counts as reached
    lift_height: float = 0.04  # m of height gained while grasped that completes a lift
    place_tolerance: float = 0.03  # m, horizontal; LIBERO's `on` predicate needs < 3 cm
    done_weight: float = 0.2  # share of progress that only the sub-goal's done condition gives
    push_distance: float = 0.10  # m of displacement that completes a push with no target
    use_text_encoder: bool = True  # sentence-embedding tie-breaks (loads MiniLM on first need)
    min_similarity: float = 0.55  # cosine needed to match a phrase that shares no word with any name

    def __post_init__(self) -> None:
        for name in ("reach_tolerance", "lift_height", "place_tolerance", "push_distance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"StateCriticConfig.{name} must be a positive distance, got {getattr(self, name)}")
        if not 0.0 < self.done_weight < 1.0:
            raise ConfigError(f"StateCriticConfig.done_weight must lie in (0, 1), got {self.done_weight}")
        if not 0.0 < self.min_similarity <= 1.0:
            raise ConfigError(f"StateCriticConfig.min_similarity must lie in (0, 1], got {self.min_similarity}")


@dataclass(frozen=True)
class Joint:
    name: str
    closed: float  # at or beyond this the fixture is closed (off)
    open: float  # at or beyond this it is open (on)

    def fraction_open(self, qpos: float) -> float:
        return float(np.clip((qpos - self.closed) / (self.open - self.closed), 0.0, 1.0))

    def is_open(self, qpos: float) -> bool:
        """Strictly past the open threshold, as the tasks' checks compare (Door: hinge > 0.3)."""
        return (qpos - self.open) * np.sign(self.open - self.closed) > 0

    def is_closed(self, qpos: float) -> bool:
        return (self.closed - qpos) * np.sign(self.open - self.closed) > 0


@dataclass(frozen=True)
class Resolution:
    """How one sub-goal is scored in one task's scene (``describe`` lists these for the UI)."""

    subgoal: SubGoal
    scorer: str  # the skill, or "task_success" when the sub-goal could not be grounded
    object: str | None = None  # simulator names
    target: str | None = None
    joints: tuple[Joint, ...] = ()
    settled_by: str | None = None  # place/push: "predicate", "success" or "contact"
    predicate: tuple[str, ...] | None = None  # LIBERO's predicate that decides done
    lift_to: float | None = None  # lift: the height (m, world) the task itself calls lifted
    note: str = ""  # how phrases matched, or why the sub-goal fell back


@dataclass(frozen=True)
class _Entity:
    key: str  # simulator name: an object's raw name or a LIBERO region site
    label: str
    aliases: tuple[str, ...] = ()
    is_region: bool = False
    has_model: bool = False  # a simulated body: grasp and contact checks, collision boxes
    parent: str | None = None  # the fixture a region belongs to
    joints: tuple[str, ...] = ()  # a drawer region's slide joint


@dataclass
class _Scene:
    entities: dict[str, _Entity]
    goal: list[list[str]]
    drawers: list[str] = field(default_factory=list)  # region keys with a joint

    @property
    def objects(self) -> list[_Entity]:
        return [e for e in self.entities.values() if not e.is_region]


def _category(raw_name: str) -> str:
    head, _, tail = raw_name.rpartition("_")
    return head if tail.isdigit() else raw_name


def _region_label(name: str, is_drawer: bool) -> str:
    words = [w for w in name.split("_") if not w.isdigit() and w not in _REGION_NOISE]
    return " ".join(words + (["drawer"] if is_drawer else []))


def _approach(distance: float, start: float, tolerance: float) -> float:
    if start <= tolerance:
        return 1.0
    return float(np.clip((start - distance) / (start - tolerance), 0.0, 1.0))


def _thresholds(done: Sequence[float], undone: Sequence[float]) -> tuple[float, float]:
    """(closed, open) from LIBERO's ranges: the ends of the two ranges that face each other."""
    if max(done) <= min(undone):  # opening lowers the joint (drawers pull out to negative qpos)
        return min(undone), max(done)
    return max(undone), min(done)


class StateProgressCritic:
    """Privileged-state progress critic (stand-in for VLAC). Build with ``StateCriticConfig`` fields."""

    name = "state (privileged simulator state; stand-in for VLAC)"
    requires_env = True

    def __init__(self, **options) -> None:
        known = {f.name for f in fields(StateCriticConfig)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ConfigError(f"unknown state-critic option(s) {unknown}; known: {sorted(known)}")
        self.config = StateCriticConfig(**options)
        encode = self._encode if self.config.use_text_encoder else None
        self.matcher = PhraseMatcher(encode, self.config.min_similarity)
        self._scenes: dict[str, _Scene] = {}
        self._resolutions: dict[tuple, list[Resolution]] = {}
        self._episode: tuple | None = None  # (env id, sub-goals) the references below belong to
        self._start: list[float | np.ndarray | None] = []
        self._geoms: dict[str, np.ndarray] = {}
        self._gripper: frozenset[int] = frozenset()

    @staticmethod
    def _encode(texts: list[str]) -> np.ndarray:
        from agentic_vla.text_encoder import get_text_encoder
        return get_text_encoder().encode(texts)

    # ------------------------------------------------------------------ ProgressCritic
    def begin_episode(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> None:
        env = self._env(context)
        priv = env.privileged
        resolutions = self.resolve(env, subgoals)
        entities = self._scene(env).entities
        # Collision geoms are re-read every episode: a hard reset may rebuild the model.
        self._geoms = {r.object: self._collision_geoms(env, entities[r.object]) for r in resolutions
                       if r.scorer == "reach" and (entities[r.object].has_model or entities[r.object].joints)}
        model = env.raw.sim.model
        gripper = model.body_name2id(env.raw.robots[0].gripper.root_body)
        self._gripper = frozenset(self._subtree_geoms(model, {gripper}).tolist())
        self._start = [self._reference(env, priv, r) for r in resolutions]
        self._episode = (id(env), tuple(subgoals))

    def progress(self, context: CriticContext, subgoals: Sequence[SubGoal]) -> np.ndarray:
        env = self._env(context)
        if self._episode != (id(env), tuple(subgoals)):
            logger.debug("state critic: progress() before begin_episode(); taking the current state as the start")
            self.begin_episode(context, subgoals)
        priv = env.privileged
        return np.array([self._score(env, priv, r, start)
                         for r, start in zip(self.resolve(env, subgoals), self._start)])

    def describe(self, env, subgoals: Sequence[SubGoal]) -> list[dict]:
        """One row per sub-goal: what it was grounded to, for logs and the Prefect UI."""
        return [{"subgoal": r.subgoal.text, "skill": r.subgoal.skill, "scorer": r.scorer, "object": r.object,
                 "target": r.target, "joints": [j.name for j in r.joints], "settled_by": r.settled_by,
                 "note": r.note} for r in self.resolve(env, subgoals)]

    # ------------------------------------------------------------------ grounding
    def resolve(self, env, subgoals: Sequence[SubGoal]) -> list[Resolution]:
        key = (env.task.name, tuple(subgoals))
        if key not in self._resolutions:
            scene = self._scene(env)
            resolutions = [self._resolve(env, scene, s) for s in subgoals]
            for r in resolutions:
                if r.scorer == FALLBACK:
                    logger.warning("state critic, %s: cannot ground sub-goal %r (%s); scoring it by the task's "
                                   "success only", env.task.name, r.subgoal.text, r.note)
            self._resolutions[key] = resolutions
        return self._resolutions[key]

    def _scene(self, env) -> _Scene:
        name = env.task.name
        if name not in self._scenes:
            entities = {}
            for ref in env.objects:
                aliases = NAME_ALIASES.get(_category(ref.raw_name), ())
                entities[ref.raw_name] = _Entity(ref.raw_name, ref.name, aliases, has_model=ref.model is not None)
            goal = env.privileged.goal_predicates()
            sites = getattr(env.raw, "object_sites_dict", {})  # LIBERO's regions; robosuite has none
            drawers = [n for n, site in sites.items() if getattr(site, "joints", None)]
            # The table's own regions are where objects start (``main_table_plate_region``) and would
            # only mislead, unless the goal names one; fixtures' regions (drawers, a stove's cook
            # region, the top of a cabinet) are places an instruction may speak of.
            goal_regions = [a for p in goal for a in p[1:] if a in sites]
            fixture_regions = [n for n, site in sites.items() if getattr(site, "parent_name", None)]
            for region in dict.fromkeys(goal_regions + fixture_regions):
                site = sites[region]
                joints = tuple(getattr(site, "joints", None) or ())
                entities[region] = _Entity(region, _region_label(region, bool(joints)), is_region=True,
                                           parent=getattr(site, "parent_name", None), joints=joints)
            self._scenes[name] = _Scene(entities, goal, drawers)
        return self._scenes[name]

    def _match(self, phrase: str, entities: list[_Entity], preferred: set[str]) -> Match:
        candidates = [Candidate(e.key, (e.label,) + e.aliases, e.key in preferred) for e in entities]
        return self.matcher.match(phrase, candidates)

    def _resolve(self, env, scene: _Scene, subgoal: SubGoal) -> Resolution:
        skill = subgoal.skill
        goal_things = {a for p in scene.goal for a in (p[1:2] if len(p) > 2 else p[1:])}
        pool = scene.objects + [scene.entities[d] for d in scene.drawers]
        found = self._match(subgoal.object, pool, goal_things)
        if found.key is None:
            names = ", ".join(e.label for e in pool)
            return Resolution(subgoal, FALLBACK, note=f"no scene object matches {subgoal.object!r} (scene: {names})")
        entity = scene.entities[found.key]
        note = f"{subgoal.object!r} -> {entity.label!r} ({found.how})"
        if skill in ("grasp", "lift", "place", "push") and not entity.has_model:
            return Resolution(subgoal, FALLBACK, entity.key, note=f"{note}: not a movable body, cannot {skill} it")
        if skill in ARTICULATED:
            joints = self._joints(env, entity, skill, subgoal.object)
            if not joints:
                verb = skill.replace("_", " ")
                return Resolution(subgoal, FALLBACK, entity.key, note=f"{note}: it has no joint to {verb}")
            # LIBERO's predicate speaks of all the entity's joints; words that picked some of them
            # ("top" of a cabinet matched as a whole) leave done to those joints' thresholds.
            predicate = None
            if (entity.key in getattr(env.raw, "object_states_dict", {})
                    and {j.name for j in joints} == set(self._joint_names(env, entity))):
                predicate = (_LIBERO_PREDICATES[skill], entity.key)
            return Resolution(subgoal, skill, entity.key, joints=joints, predicate=predicate, note=note)
        if skill in ("place", "push"):
            return self._resolve_target(env, scene, subgoal, entity, note)
        if skill == "lift":
            lifted = ROBOSUITE_LIFTED.get(env.task.metadata.get("env_name"))
            if lifted is not None and lifted[0] == entity.key:
                return Resolution(subgoal, skill, entity.key, lift_to=float(env.raw.table_offset[2]) + lifted[1],
                                  note=note + "; lifted as the task defines it")
        return Resolution(subgoal, skill, entity.key, note=note)

    def _resolve_target(self, env, scene: _Scene, subgoal: SubGoal, entity: _Entity, note: str) -> Resolution:
        goal_targets = {p[2]: p[0] for p in scene.goal if len(p) > 2 and p[1] == entity.key}
        if subgoal.target.strip():
            pool = [e for e in scene.entities.values() if e.key != entity.key]
            found = self._match(subgoal.target, pool, set(goal_targets))
            if found.key is None:
                return Resolution(subgoal, FALLBACK, entity.key,
                                  note=f"{note}; no scene object or region matches the target {subgoal.target!r}")
            target = scene.entities[found.key]
            note += f"; target {subgoal.target!r} -> {target.label!r} ({found.how})"
        elif goal_targets:
            target = scene.entities[next(iter(goal_targets))]
            note += f"; target from the task's goal: {target.label!r}"
        elif subgoal.skill == "push":
            return Resolution(subgoal, "push", entity.key, note=note + "; no target: scored by displacement")
        else:
            return Resolution(subgoal, FALLBACK, entity.key, note=f"{note}; no target given and the goal names none")
        if scene.goal:  # LIBERO: its predicates can be evaluated for any pair of scene entities
            predicate = (goal_targets.get(target.key, "on"), entity.key, target.key)
            return Resolution(subgoal, subgoal.skill, entity.key, target.key, settled_by="predicate",
                              predicate=predicate, note=note)
        own = ROBOSUITE_PLACEMENTS.get(env.task.metadata.get("env_name")) == (entity.key, target.key)
        settled_by = "contact" if target.has_model and not own else "success"
        return Resolution(subgoal, subgoal.skill, entity.key, target.key, settled_by=settled_by, note=note)

    @staticmethod
    def _joint_names(env, entity: _Entity) -> list[str]:
        """The slide and hinge joints of a drawer region or of a fixture, by name."""
        if entity.joints:
            return list(entity.joints)
        model = env.raw.sim.model
        return [model.joint_id2name(j) for j in range(model.njnt) if model.jnt_type[j] in (_MJ_SLIDE, _MJ_HINGE)
                and (model.joint_id2name(j) or "").startswith(entity.key + "_")]

    def _joints(self, env, entity: _Entity, skill: str, phrase: str) -> tuple[Joint, ...]:
        names = self._joint_names(env, entity)
        if entity.joints:  # a drawer region
            fixture = entity.parent
        else:
            fixture = entity.key
            # "top drawer", "middle drawer": a word of the phrase that names one of the joints.
            words = content_words(phrase)
            named = [n for n in names if words & set(n[len(entity.key) + 1:].split("_"))]
            names = named or names
        robosuite = [Joint(n, *ROBOSUITE_JOINTS[n]) for n in names if n in ROBOSUITE_JOINTS]
        if robosuite:
            return tuple(robosuite)
        try:
            ranges = env.privileged.object_model(fixture).object_properties["articulation"]
        except (KeyError, AttributeError, TypeError):
            return ()
        done_key, undone_key = _LIBERO_RANGES[skill]
        if not ranges.get(done_key) or not ranges.get(undone_key):
            return ()  # e.g. "open the stove": the fixture articulates, but not that way
        closed, opened = _thresholds(ranges[done_key], ranges[undone_key])
        return tuple(Joint(n, closed, opened) for n in names)

    # ------------------------------------------------------------------ scoring
    @staticmethod
    def _env(context: CriticContext):
        if context.env is None or not hasattr(context.env, "privileged"):
            raise ValueError("the state critic reads privileged simulator state: call it inside the environment "
                             "worker with CriticContext.env set (requires_env=True)")
        return context.env

    @staticmethod
    def _position(priv, key: str, is_region: bool) -> np.ndarray:
        return priv.site_pos(key) if is_region else priv.object_pos(key)

    def _target_position(self, env, priv, r: Resolution) -> np.ndarray:
        return self._position(priv, r.target, self._scene(env).entities[r.target].is_region)

    @classmethod
    def _collision_geoms(cls, env, entity: _Entity) -> np.ndarray:
        """An object's collision geoms; a drawer's are those of the bodies its joints move (the
        handle the gripper reaches for, not the region's centre inside the drawer)."""
        model = env.raw.sim.model
        if entity.has_model:
            roots = {model.body_name2id(env.privileged.object_model(entity.key).root_body)}
        else:
            roots = {int(model.jnt_bodyid[model.joint_name2id(j)]) for j in entity.joints}
        return cls._subtree_geoms(model, roots)

    @staticmethod
    def _subtree_geoms(model, roots: set[int]) -> np.ndarray:
        in_subtree = np.zeros(model.nbody, dtype=bool)
        for body in range(model.nbody):  # parents precede children in MuJoCo's body order
            in_subtree[body] = body in roots or (body > 0 and in_subtree[model.body_parentid[body]])
        return np.array([g for g in range(model.ngeom) if in_subtree[model.geom_bodyid[g]]
                         and (model.geom_contype[g] or model.geom_conaffinity[g])], dtype=int)

    def _touching(self, env, key: str) -> bool:
        """Whether the gripper is in contact with the object's collision geoms."""
        geoms = self._geoms.get(key)
        if geoms is None or not len(geoms):
            return False
        data = env.raw.sim.data
        mine = set(geoms.tolist())
        for i in range(data.ncon):
            a, b = int(data.contact[i].geom1), int(data.contact[i].geom2)
            if (a in self._gripper and b in mine) or (b in self._gripper and a in mine):
                return True
        return False

    def _reach_distance(self, env, priv, key: str) -> float:
        point = priv.eef_pos()
        geoms = self._geoms.get(key)
        if geoms is None or not len(geoms):
            return float(np.linalg.norm(self._position(priv, key, self._scene(env).entities[key].is_region) - point))
        model, data = env.raw.sim.model, env.raw.sim.data
        rot = np.asarray(data.geom_xmat[geoms]).reshape(-1, 3, 3)
        centre = np.asarray(data.geom_xpos[geoms]) + np.einsum("nij,nj->ni", rot, model.geom_aabb[geoms, :3])
        local = np.einsum("nji,nj->ni", rot, point - centre)  # the point in each box's own frame
        outside = np.maximum(np.abs(local) - model.geom_aabb[geoms, 3:], 0.0)
        return float(np.linalg.norm(outside, axis=1).min())

    def _reference(self, env, priv, r: Resolution):
        if r.scorer == "reach":
            return self._reach_distance(env, priv, r.object)
        if r.scorer == "lift":
            return float(priv.object_pos(r.object)[2])
        if r.scorer in ("place", "push"):
            if r.target is None:
                return priv.object_pos(r.object)[:2].copy()
            return float(np.linalg.norm(priv.object_pos(r.object)[:2] - self._target_position(env, priv, r)[:2]))
        return None

    def _score(self, env, priv, r: Resolution, start) -> float:
        if r.scorer == FALLBACK:
            return float(env.check_success())
        if r.scorer == "grasp":
            return float(priv.is_grasped(r.object))
        if r.scorer == "lift" and not priv.is_grasped(r.object):
            return 0.0
        shaping, done = self._shaping_and_done(env, priv, r, start)
        return 1.0 if done else (1.0 - self.config.done_weight) * shaping

    def _shaping_and_done(self, env, priv, r: Resolution, start) -> tuple[float, bool]:
        c = self.config
        if r.scorer == "reach":
            distance = self._reach_distance(env, priv, r.object)
            done = distance <= c.reach_tolerance or self._touching(env, r.object)
            return _approach(distance, start, c.reach_tolerance), done
        if r.scorer == "lift":
            height = float(priv.object_pos(r.object)[2])
            goal = r.lift_to if r.lift_to is not None else start + c.lift_height
            return float(np.clip((height - start) / max(goal - start, 1e-3), 0.0, 1.0)), height > goal
        if r.scorer in ARTICULATED:
            qpos = [priv.joint_qpos(j.name) for j in r.joints]
            if r.scorer in ("open", "turn_on"):
                shaping = max(j.fraction_open(q) for j, q in zip(r.joints, qpos))
                done = any(j.is_open(q) for j, q in zip(r.joints, qpos))
            else:
                shaping = min(1.0 - j.fraction_open(q) for j, q in zip(r.joints, qpos))
                done = all(j.is_closed(q) for j, q in zip(r.joints, qpos))
            if r.predicate:
                done = priv.eval_predicate(list(r.predicate))
            return shaping, done
        if r.target is None:  # a push with no target
            moved = float(np.linalg.norm(priv.object_pos(r.object)[:2] - start))
            return float(np.clip(moved / c.push_distance, 0.0, 1.0)), moved >= c.push_distance
        distance = float(np.linalg.norm(priv.object_pos(r.object)[:2] - self._target_position(env, priv, r)[:2]))
        approach = _approach(distance, start, c.place_tolerance)
        if r.settled_by == "predicate":
            return approach, priv.eval_predicate(list(r.predicate))
        if r.settled_by == "success":
            return approach, env.check_success()
        if r.scorer == "push":
            return approach, distance <= c.place_tolerance
        return approach, priv.in_contact(r.object, r.target) and not priv.is_grasped(r.object)
