"""Scripted experts for libero_goal and libero_10 (LIBERO-Long), planned from the BDDL goal.

Every task's goal is a conjunction of predicates (``env.privileged.goal_predicates()``):

    ['in', obj, region] / ['on', obj, target]  -> pick obj, carry it above the target, lower, release
    ['open', drawer_region] / ['close', ...]   -> pull / push the drawer's slide joint
    ['close', 'microwave_1']                   -> swing the door shut
    ['turnon', stove] / ['turnoff', stove]     -> grasp the knob and twist it about +z

``plan_for_goal`` turns each predicate into phases of ``agentic_vla.experts.primitives`` and
sequences them (open before putting something inside, put inside before closing, twist a knob
before a pot stands next to it). A predicate already true at reset is skipped, since several
init states start with a drawer open or a stove on. What differs between objects is only how to
hold them (``GRASPS``); targets come from LIBERO's own site geometry, read at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from agentic_vla.envs.base import TaskSpec
from agentic_vla.experts.primitives import (
    CLOSE, OPEN, Context, Hold, MoveTo, Phase, RotateZ, SetHeading, WaypointExpert, pick, place, push, relative, rot_z,
)


# ---------------------------------------------------------------------- geometry from the simulator
def _body_id(ctx: Context, name: str) -> int:
    raw = ctx.env.raw
    obj = raw.objects_dict.get(name) or raw.fixtures_dict[name]
    return raw.sim.model.body_name2id(obj.root_body)


def _subtree_geoms(model, root: int) -> list[int]:
    """Collision geoms of the bodies below ``root`` (an object and its links)."""
    geoms = []
    for g in range(model.ngeom):
        body = model.geom_bodyid[g]
        while body not in (0, root):
            body = model.body_parentid[body]
        if body == root and (model.geom_contype[g] or model.geom_conaffinity[g]):
            geoms.append(g)
    return geoms


def geom_corners(ctx: Context, name: str, root: int | None = None) -> np.ndarray:
    """World corners (8 per geom) of the bounding boxes of an object's collision geoms."""
    model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    points = []
    for g in _subtree_geoms(model, _body_id(ctx, name) if root is None else root):
        rot = data.geom_xmat[g].reshape(3, 3)
        local = model.geom_aabb[g][:3] + signs * model.geom_aabb[g][3:]
        points.append(data.geom_xpos[g] + local @ rot.T)
    return np.concatenate(points)


def object_extent(ctx: Context, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounds (lo, hi). Heights come from the geometry because body origins
    sit at the bottom of some meshes and at the centre of others."""
    corners = geom_corners(ctx, name)
    return corners.min(axis=0), corners.max(axis=0)


def body_rot(ctx: Context, name: str) -> np.ndarray:
    return np.array(ctx.env.raw.sim.data.body_xmat[_body_id(ctx, name)]).reshape(3, 3)


def narrow_axis(ctx: Context, name: str) -> np.ndarray:
    """Unit world xy direction across an object's footprint at its narrowest (of its two most
    horizontal body axes): boxes and books are held across it."""
    rot = body_rot(ctx, name)
    xy = geom_corners(ctx, name)[:, :2]
    axes = [rot[:2, i] / np.linalg.norm(rot[:2, i]) for i in sorted(range(3), key=lambda i: abs(rot[2, i]))[:2]]
    return min(axes, key=lambda u: float(np.ptp(xy @ u)))


def finger_yaw(ctx: Context) -> float:
    """World yaw of the line through the two fingers (the direction the gripper squeezes along)."""
    model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
    d = data.body_xpos[model.body_name2id("gripper0_leftfinger")] - data.body_xpos[model.body_name2id("gripper0_rightfinger")]
    return float(np.arctan2(d[1], d[0]))


def surface_below(ctx: Context, point: np.ndarray, ignore: tuple[str, ...] = ()) -> float:
    """Height of the first surface straight below ``point``, looking through the robot and ``ignore``."""
    import mujoco

    raw = ctx.env.raw
    model, data = raw.sim.model._model, raw.sim.data._data
    skip = [_body_id(ctx, n) for n in ignore] + [raw.sim.model.body_name2id(raw.robots[0].robot_model.root_body)]
    start = np.asarray(point, dtype=np.float64).copy()
    geom = np.zeros(1, dtype=np.int32)
    while True:
        dist = mujoco.mj_ray(model, data, start, np.array([0.0, 0.0, -1.0]), None, 1, -1, geom)
        if dist < 0:
            return float(point[2])
        start[2] -= dist + 1e-4
        if not any(_descends_from(model, int(model.geom_bodyid[geom[0]]), root) for root in skip):
            return float(start[2])


def _descends_from(model, body: int, root: int) -> bool:
    while body != 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False


def wrap_half_turn(angle: float) -> float:
    """The equivalent yaw in [-pi/2, pi/2): a parallel gripper is symmetric under a half turn."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


# ---------------------------------------------------------------------- how to hold each object
@dataclass(frozen=True)
class Grasp:
    """Where the fingertips close on an object, in the object's own frame.

    ``depth``: how far below the object's top the gripper site (between the fingertips) closes.
    ``local_xy``: grasp point relative to the body origin in the body frame (a rim, a handle).
    ``squeeze``: the body axis the fingers squeeze along ("x", "y"), "narrow" for across the
    footprint's narrow side, or None to keep the gripper's heading.
    """

    depth: float = 0.02
    local_xy: tuple[float, float] = (0.0, 0.0)
    squeeze: str | None = None


GRASPS = {
    # Cans: 6.3 cm wide, fits the 8 cm opening straight down.
    "alphabet_soup": Grasp(depth=0.03),
    "tomato_sauce": Grasp(depth=0.03),
    # Flat boxes (1.8 cm tall): across their short side, fingertips near the middle of the box.
    "cream_cheese": Grasp(depth=0.012, squeeze="narrow"),
    "butter": Grasp(depth=0.012, squeeze="narrow"),
    "chocolate_pudding": Grasp(depth=0.015, squeeze="narrow"),
    # The bowl (10.7 cm) is wider than the open gripper: one finger inside the rim.
    "akita_black_bowl": Grasp(depth=0.015, local_xy=(0.0, 0.047), squeeze="y"),
    # Mugs: the rim on the side away from the handle (the handle is along body +x), cup centre
    # 1.8 cm behind the body origin.
    "porcelain_mug": Grasp(depth=0.015, local_xy=(-0.058, 0.0), squeeze="x"),
    "white_yellow_mug": Grasp(depth=0.015, local_xy=(-0.058, 0.0), squeeze="x"),
    "red_coffee_mug": Grasp(depth=0.015, local_xy=(-0.058, 0.0), squeeze="x"),
    # Moka pot: by its handle (body +y), a 1.4 cm thick vertical bar.
    "moka_pot": Grasp(depth=0.02, local_xy=(0.0, 0.075), squeeze="x"),
    # The book stands on its spine: from the top, across its thickness.
    "black_book": Grasp(depth=0.03, squeeze="narrow"),
    # Wine bottle: the neck, from above.
    "wine_bottle": Grasp(depth=0.03),
    "plate": Grasp(depth=0.01, local_xy=(0.0, 0.06), squeeze="y"),
}


def category(name: str) -> str:
    """'moka_pot_2' -> 'moka_pot'."""
    head, _, tail = name.rpartition("_")
    return head if tail.isdigit() else name


def grasp_for(name: str) -> Grasp:
    return GRASPS.get(category(name), Grasp())


def grasp_point(ctx: Context, name: str) -> np.ndarray:
    """Where the gripper site closes on ``name`` now (tracked: objects settle after reset)."""
    g = grasp_for(name)
    rot = body_rot(ctx, name)
    point = ctx.priv.object_pos(name) + rot[:, :2] @ np.asarray(g.local_xy)
    point[2] = object_extent(ctx, name)[1][2] - g.depth
    return point


def squeeze_yaw(ctx: Context, name: str) -> float | None:
    """World yaw the fingers should squeeze along for ``name``, or None to keep the heading."""
    axis = grasp_for(name).squeeze
    if axis is None:
        return None
    u = narrow_axis(ctx, name) if axis == "narrow" else body_rot(ctx, name)[:2, "xyz".index(axis)]
    return float(np.arctan2(u[1], u[0]))


def turn_fingers(name: str, yaw: Callable[[Context], float | None]) -> SetHeading:
    """From the next phase on, hold a heading whose fingers squeeze along world ``yaw(ctx)``
    (evaluated when the phase starts; None keeps the heading)."""
    def rotation(ctx: Context) -> np.ndarray:
        target = yaw(ctx)
        if target is None:
            return ctx.target_rot
        return rot_z(wrap_half_turn(target - finger_yaw(ctx))) @ ctx.target_rot
    return SetHeading(name, rotation)


# ---------------------------------------------------------------------- skills, as phase lists
def pick_object(name: str) -> list[Phase]:
    return [turn_fingers(f"heading/{name}", lambda ctx: squeeze_yaw(ctx, name)),
            *pick(name, lambda ctx: grasp_point(ctx, name), hover=0.12, lift=0.15, retries=2)]


def resting_offset(ctx: Context, name: str) -> float:
    """Height of ``name``'s body origin above its lowest point (measured before it is lifted)."""
    key = f"rest/{name}"
    if key not in ctx.memory:
        ctx.memory[key] = float(ctx.priv.object_pos(name)[2] - object_extent(ctx, name)[0][2])
    return ctx.memory[key]


def place_on_target(ctx: Context, name: str, target: str, dxy: np.ndarray) -> np.ndarray:
    """Where ``name``'s origin should be to stand on (or in) ``target``, just above the surface."""
    if target in ctx.env.raw.object_sites_dict:
        site = ctx.priv.site_pos(target)
        half_z = abs(ctx.env.raw.object_sites_dict[target].size[2])
        # Look down from the region's top: the floor of a basket, drawer or compartment, a stove top.
        xy = site[:2] + dxy
        floor = surface_below(ctx, np.array([*xy, site[2] + half_z]), ignore=(name,))
    else:
        xy = ctx.priv.object_pos(target)[:2] + dxy
        floor = object_extent(ctx, target)[1][2]
    return np.array([*xy, floor + resting_offset(ctx, name) + 0.015])


def pick_and_place(ctx: Context, name: str, target: str, dxy: np.ndarray) -> list[Phase]:
    # Carry high enough that the object's bottom clears the target's rim (a basket is 14 cm tall).
    target_owner = ctx.env.raw.object_sites_dict[target].parent_name if target in ctx.env.raw.object_sites_dict else target
    floor = place_on_target(ctx, name, target, dxy)[2] - resting_offset(ctx, name)
    hover = max(0.10, object_extent(ctx, target_owner)[1][2] - floor + 0.05)
    return [*pick_object(name),
            *place(name, lambda c: place_on_target(c, name, target, dxy), hover=hover, retreat=0.10)]


# ---------------------------------------------------------------------- articulated fixtures
@dataclass(frozen=True)
class Drawer:
    """A cabinet drawer behind a region name like 'wooden_cabinet_1_top_region'."""

    joint: str
    body: int

    @staticmethod
    def of(ctx: Context, region: str) -> "Drawer":
        joint = ctx.env.raw.object_sites_dict[region].joints[0]
        model = ctx.env.raw.sim.model
        return Drawer(joint, int(model.jnt_bodyid[model.joint_name2id(joint)]))

    def out(self, ctx: Context) -> np.ndarray:
        """World direction the drawer slides to open: LIBERO's cabinets open toward negative qpos."""
        model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
        axis = np.array(data.body_xmat[self.body]).reshape(3, 3) @ model.jnt_axis[model.joint_name2id(self.joint)]
        return -axis

    def handle(self, ctx: Context) -> np.ndarray:
        """Centre of the drawer's handle bar: its geom that sticks out furthest along ``out``."""
        corners = geom_corners(ctx, "", root=self.body).reshape(-1, 8, 3)
        centres = corners.mean(axis=1)
        return centres[int(np.argmax(centres @ self.out(ctx)))]

    def qpos(self, ctx: Context) -> float:
        return ctx.priv.joint_qpos(self.joint)


DRAWER_OPEN, DRAWER_SHUT = -0.15, 0.002  # LIBERO: open below -0.14, closed above 0.0


def open_drawer(region: str) -> list[Phase]:
    """Grasp the handle bar (one finger slides into the gap behind it) and pull the drawer out."""
    def at_handle(dz: float, behind: float = 0.0):
        def target(ctx: Context) -> np.ndarray:
            drawer = Drawer.of(ctx, region)
            return drawer.handle(ctx) + drawer.out(ctx) * behind + np.array([0.0, 0.0, dz])
        return target

    pulled = lambda ctx: Drawer.of(ctx, region).qpos(ctx) < DRAWER_OPEN  # noqa: E731
    return [
        MoveTo(f"hover/{region}", at_handle(0.10), OPEN, tol=0.01, max_steps=80),
        MoveTo(f"descend/{region}", at_handle(-0.005), OPEN, tol=0.006, max_steps=50),
        Hold(f"grip/{region}", 12, CLOSE),
        MoveTo(f"pull/{region}", lambda ctx: ctx.eef() + Drawer.of(ctx, region).out(ctx) * 0.05, CLOSE,
               max_steps=60, speed=0.5, until=pulled),
        Hold(f"let-go/{region}", 10, OPEN),
        MoveTo(f"retreat/{region}", relative((0.0, 0.0, 0.10)), OPEN, tol=0.02, max_steps=30),
    ]


def close_drawer(region: str) -> list[Phase]:
    """Push the drawer front (its handle) with closed fingers until the slide is shut."""
    def in_front(dz: float, ahead: float):
        def target(ctx: Context) -> np.ndarray:
            drawer = Drawer.of(ctx, region)
            return drawer.handle(ctx) + drawer.out(ctx) * ahead + np.array([0.0, 0.0, dz])
        return target

    shut = lambda ctx: Drawer.of(ctx, region).qpos(ctx) > DRAWER_SHUT  # noqa: E731
    return [
        MoveTo(f"approach/{region}", in_front(0.10, 0.05), CLOSE, tol=0.01, max_steps=80),
        MoveTo(f"lower/{region}", in_front(0.0, 0.05), CLOSE, tol=0.008, max_steps=50),
        MoveTo(f"push/{region}", lambda ctx: ctx.eef() - Drawer.of(ctx, region).out(ctx) * 0.05, CLOSE,
               max_steps=80, speed=0.6, until=shut),
        MoveTo(f"back-off/{region}", in_front(0.08, 0.08), CLOSE, tol=0.02, max_steps=30),
    ]


KNOB_ON = 0.6  # LIBERO: a stove is on at knob qpos >= 0.5


def turn_on_stove(stove: str) -> list[Phase]:
    """Grasp the knob's handle bar across its thickness and twist it about +z (position held)."""
    joint = f"{stove}_button"

    def knob_rot(ctx: Context) -> np.ndarray:
        model = ctx.env.raw.sim.model
        return np.array(ctx.env.raw.sim.data.body_xmat[model.jnt_bodyid[model.joint_name2id(joint)]]).reshape(3, 3)

    def handle(dz: float):
        def target(ctx: Context) -> np.ndarray:
            model = ctx.env.raw.sim.model
            body = int(model.jnt_bodyid[model.joint_name2id(joint)])
            top = geom_corners(ctx, "", root=body)[:, 2].max()
            return np.array([*ctx.env.raw.sim.data.body_xpos[body][:2], top - 0.02 + dz])
        return target

    on = lambda ctx: ctx.priv.joint_qpos(joint) > KNOB_ON  # noqa: E731
    return [
        turn_fingers(f"heading/{stove}", lambda ctx: float(np.arctan2(*knob_rot(ctx)[1::-1, 1]))),
        MoveTo(f"hover/{stove}", handle(0.08), OPEN, tol=0.01, max_steps=80),
        MoveTo(f"descend/{stove}", handle(0.0), OPEN, tol=0.006, max_steps=50),
        Hold(f"grip/{stove}", 12, CLOSE),
        RotateZ(f"twist/{stove}", 1.2, CLOSE, max_steps=60, until=on),
        Hold(f"let-go/{stove}", 10, OPEN),
        MoveTo(f"retreat/{stove}", relative((0.0, 0.0, 0.10)), OPEN, tol=0.02, max_steps=30),
    ]


# ---------------------------------------------------------------------- from a BDDL goal to a plan
# Open a drawer before putting something in it, twist a knob before a pot stands by it, close
# a drawer or door last.
_ORDER = {"open": 0, "turnon": 1, "in": 2, "on": 2, "close": 3}


def _is_drawer_region(ctx: Context, name: str) -> bool:
    site = ctx.env.raw.object_sites_dict.get(name)
    return site is not None and bool(getattr(site, "joints", None))


def plan_for_goal(ctx: Context) -> list[Phase]:
    """Phases that make every goal predicate true, skipping those already true at reset."""
    goal = sorted(ctx.priv.goal_predicates(), key=lambda p: _ORDER[p[0]])
    # Several objects onto one target stand side by side along x instead of on top of each other.
    placements: dict[str, list[str]] = {}
    for op, *args in goal:
        if op in ("in", "on"):
            placements.setdefault(args[1], []).append(args[0])
    for names in placements.values():
        for name in names:
            resting_offset(ctx, name)  # measured now, while everything is at rest

    phases: list[Phase] = []
    for predicate in goal:
        if ctx.priv.eval_predicate(predicate):
            continue
        op, *args = predicate
        if op in ("in", "on"):
            name, target = args
            if _is_drawer_region(ctx, target) and Drawer.of(ctx, target).qpos(ctx) > DRAWER_OPEN:
                phases += open_drawer(target)
            group = placements[target]
            dx = 0.0 if len(group) == 1 else 0.06 * (group.index(name) - (len(group) - 1) / 2)
            phases += pick_and_place(ctx, name, target, np.array([dx, 0.0]))
        elif op == "open":
            phases += open_drawer(args[0])
        elif op == "close" and _is_drawer_region(ctx, args[0]):
            phases += close_drawer(args[0])
        elif op == "turnon":
            phases += turn_on_stove(args[0])
        else:
            raise NotImplementedError(f"no skill for {predicate}")
    return phases


def make_expert(task_spec: TaskSpec) -> WaypointExpert | None:
    """The goal-driven expert for a libero_goal or libero_10 task, or None if one predicate has no skill."""
    goal = task_spec.metadata.get("goal", [])
    if not goal or any(p[0] not in _ORDER for p in goal):
        return None
    return WaypointExpert(plan_for_goal, name=f"libero_long_goal:{task_spec.name}")
