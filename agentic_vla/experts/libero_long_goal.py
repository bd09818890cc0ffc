"""Scripted experts for libero_goal and libero_10 (LIBERO-Long), planned from the BDDL goal.

Every task's goal is a conjunction of predicates (``env.privileged.goal_predicates()``):

    ['in', obj, region] / ['on', obj, target]  -> pick obj, carry it above the target, lower until
                                                  it lands, release; into an enclosed region (a
                                                  microwave) slide it in through the opening
    ['open', drawer_region] / ['close', ...]   -> pull / push the drawer by its handle
                                                  (``agentic_vla.experts.articulated``)
    ['close', fixture]                         -> swing a hinged door (a microwave's) shut
    ['turnon', stove]                          -> grasp the knob's handle and twist it about +z

A goal with any other predicate (opening a hinged door) gets no expert: ``make_expert`` returns
None rather than an expert that is bound to fail.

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
from agentic_vla.experts.articulated import Drawer, close_door, close_drawer, joint_body, open_drawer, part_corners
from agentic_vla.experts.primitives import (
    CLOSE, OPEN, CarryTo, Context, Hold, MoveTo, Phase, RetryIf, RotateZ, SetHeading, WaypointExpert,
    _descends_from, fingers_along, object_box, relative, resolve, rot_z, yaw_of,
)


# ---------------------------------------------------------------------- geometry from the simulator
def entity_top(ctx: Context, name: str) -> float | None:
    """Highest point of a scene object or fixture; None for the table, which LIBERO does not register."""
    raw = ctx.env.raw
    entity = raw.get_object(name)
    if entity is None:
        return None
    return float(part_corners(ctx, raw.sim.model.body_name2id(entity.root_body))[..., 2].max())


def landed(ctx: Context, name: str, support: str) -> bool:
    """A carried object has come down on its support: it touches it, or (for a support LIBERO
    does not register, the table) the hand has kept going down while the object stayed."""
    raw = ctx.env.raw
    entity = raw.get_object(support)
    if entity is not None and raw.check_contact(raw.get_object(name), entity):
        return True
    carried = ctx.memory.get(f"offset/{name}")
    return carried is not None and (ctx.priv.object_pos(name) - ctx.eef())[2] - carried[2] > 0.004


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
    round: bool = False  # round about its z axis: the rim grasp may be taken anywhere around it


GRASPS = {
    # Cans: 6.3 cm wide, fits the 8 cm opening straight down.
    "alphabet_soup": Grasp(depth=0.03),
    "tomato_sauce": Grasp(depth=0.03),
    # Flat boxes (1.8 cm tall): across their short side, fingertips near the middle of the box.
    "cream_cheese": Grasp(depth=0.012, squeeze="narrow"),
    "butter": Grasp(depth=0.012, squeeze="narrow"),
    "chocolate_pudding": Grasp(depth=0.015, squeeze="narrow"),
    # The bowl (10.7 cm) is wider than the open gripper: one finger inside the rim.
    "akita_black_bowl": Grasp(depth=0.008, local_xy=(0.0, 0.047), squeeze="y", round=True),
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
    "plate": Grasp(depth=0.01, local_xy=(0.0, 0.06), squeeze="y", round=True),
}


def category(name: str) -> str:
    """'moka_pot_2' -> 'moka_pot'."""
    head, _, tail = name.rpartition("_")
    return head if tail.isdigit() else name


# Held by the handle instead when going into an enclosed container (a microwave): the hand then
# stays outside, in front of the opening. The white-and-yellow mug's handle is a loop at body
# +x (0.015..0.068), 1.8 cm wide along body y, from 0.017 to 0.086 up; its cup's top is 0.103 up.
# Closing 2.5 cm below the top keeps the hand (2.6 cm above the site) over the cup's rim.
HANDLE_GRASPS = {
    "white_yellow_mug": Grasp(depth=0.025, local_xy=(0.058, 0.0), squeeze="y"),
}


def grasp_for(name: str, ctx: Context | None = None) -> Grasp:
    if ctx is not None and ctx.memory.get(f"by-handle/{name}") and category(name) in HANDLE_GRASPS:
        return HANDLE_GRASPS[category(name)]
    return GRASPS.get(category(name), Grasp())


# The Panda hand seen from above: long along the finger axis, thin across it (half extents, m).
HAND_HALF_ALONG, HAND_HALF_ACROSS = 0.10, 0.03


def clear_slide(ctx: Context, name: str) -> float:
    """Offset along a box's long axis at which the hand, squeezing across the box, overlaps the
    footprints of the fewest tall neighbours (a milk carton 6 cm away blocks a centred grasp).

    Measured once per episode, before the box moves.
    """
    key = f"slide/{name}"
    if key not in ctx.memory:
        box = object_box(ctx, name)
        thin, _, long_, w_long = box.horizontal_axes()
        grasp_z = box.top - grasp_for(name, ctx).depth
        obstacles = []
        for other in ctx.env.object_names:
            raw_other = ctx.priv._ref(other).raw_name
            if raw_other == name or ctx.priv._ref(other).model is None:
                continue
            ob = object_box(ctx, other)
            if ob.top > grasp_z + 0.02 and ob.bottom < grasp_z + 0.10:
                corners = np.array([[x, y] for x in (-1, 1) for y in (-1, 1)]) * ob.half[:2] @ ob.rot[:2, :2].T
                obstacles.append(ob.center[:2] + corners)

        def overlap(offset: float) -> float:
            centre = box.center[:2] + long_ * offset
            total = 0.0
            for pts in obstacles:
                a, b = (pts - centre) @ thin, (pts - centre) @ long_
                total += (max(0.0, min(a.max(), HAND_HALF_ALONG) - max(a.min(), -HAND_HALF_ALONG))
                          * max(0.0, min(b.max(), HAND_HALF_ACROSS) - max(b.min(), -HAND_HALF_ACROSS)))
            return total

        candidates = np.linspace(-(w_long - 0.015), w_long - 0.015, 9)
        ctx.memory[key] = float(min(candidates, key=lambda c: (round(overlap(c), 5), abs(c))))
    return ctx.memory[key]


def grasp_point(ctx: Context, name: str) -> np.ndarray:
    """Where the gripper site closes on ``name`` now (tracked: objects settle after reset)."""
    g = grasp_for(name, ctx)
    box = object_box(ctx, name)
    if g.squeeze == "narrow":
        point = box.center + np.array([*box.horizontal_axes()[2], 0.0]) * clear_slide(ctx, name)
    else:
        point = ctx.priv.object_pos(name) + rot_z(ctx.memory.get(f"rim/{name}", 0.0)) @ box.rot[:, :2] @ np.asarray(g.local_xy)
    point[2] = box.top - g.depth
    return point


def squeeze_axis(ctx: Context, name: str) -> np.ndarray | None:
    """World xy direction the fingers should squeeze along for ``name``, or None to keep the heading.

    For a round object, first picks where around the rim to hold it (``rim_turn``)."""
    g = grasp_for(name, ctx)
    if g.squeeze is None:
        return None
    box = object_box(ctx, name)
    if g.squeeze == "narrow":
        return box.horizontal_axes()[0]
    turn = ctx.memory[f"rim/{name}"] = rim_turn(ctx, name) if g.round else 0.0
    return (rot_z(turn) @ box.rot[:, "xyz".index(g.squeeze)])[:2]


# The hand pointing down, above the gripper site (m): its collision box starts 2.6 cm above the
# site and ends 12.4 cm above it.
HAND_BOTTOM, HAND_TOP = 0.026, 0.124


def hand_blocked(ctx: Context, centre: np.ndarray, along: np.ndarray, z: float, skip_roots: list[int]) -> int:
    """How many of 55 points spread over the hand's footprint (fingers along ``along``, site at
    ``centre`` and height ``z``) lie inside a geom that reaches into the hand's height band."""
    obstacles = [(lo[:2] - 0.01, hi[:2] + 0.01) for lo, hi in world_boxes(ctx, skip_roots)
                 if hi[2] > z + HAND_BOTTOM and lo[2] < z + HAND_TOP]
    across = np.array([-along[1], along[0]])
    grid = np.array([centre + a * along + b * across for a in np.linspace(-HAND_HALF_ALONG, HAND_HALF_ALONG, 11)
                     for b in np.linspace(-HAND_HALF_ACROSS, HAND_HALF_ACROSS, 5)])
    inside = np.zeros(len(grid), dtype=bool)
    for lo, hi in obstacles:
        inside |= np.all((grid > lo) & (grid < hi), axis=1)
    return int(inside.sum())


def rim_turn(ctx: Context, name: str) -> float:
    """Where around a round object's rim to hold it: the turn (rad, about z) of the default rim
    point that keeps the hand's footprint out of geoms at the hand's height (an open drawer over
    a bowl), the smallest such turn; 0 when the default point is clear."""
    g = grasp_for(name, ctx)
    box = object_box(ctx, name)
    base = box.rot[:, :2] @ np.asarray(g.local_xy)
    z = box.top - g.depth
    root = ctx.env.raw.sim.model.body_name2id(ctx.priv.object_model(name).root_body)
    here = ctx.priv.object_pos(name)[:2]

    def blocked(turn: float) -> int:
        offset = (rot_z(turn) @ base)[:2]
        return hand_blocked(ctx, here + offset, offset / np.linalg.norm(offset), z, [root])

    turns = sorted((k * np.pi / 6 for k in range(-5, 7)), key=abs)
    return float(min(turns, key=lambda t: (blocked(t), abs(t))))


def turn_fingers(name: str, axis: Callable[[Context], np.ndarray | None]) -> SetHeading:
    """From the next phase on, point down with the fingers squeezing along ``axis(ctx)``
    (evaluated when the phase starts; None keeps the heading)."""
    def rotation(ctx: Context) -> np.ndarray:
        direction = axis(ctx)
        return ctx.target_rot if direction is None else fingers_along(direction, yaw_of(ctx.target_rot))
    return SetHeading(name, rotation)


# ---------------------------------------------------------------------- pick and place
class Approach(MoveTo):
    """``MoveTo`` without the integral term: an empty hand needs none, and near a knob or an object
    it wound up against contact (a knob's descend timed out 2 cm off its handle, a mug's grasp
    missed twice)."""

    KI = 0.0


class Transit(MoveTo):
    """Travel to above a target at no less than the height the hand starts from (taken at the
    phase's start): an empty hand leaving a fixture (an open drawer, a basket) goes over it
    rather than through it, then the next phase comes straight down."""

    def __init__(self, name: str, target: Callable[[Context], np.ndarray]) -> None:
        super().__init__(name, target, OPEN, tol=0.02, max_steps=80)
        self._z = 0.0

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        self._z = float(ctx.eef()[2])

    def goal(self, ctx: Context) -> np.ndarray:
        target = resolve(self.target, ctx)
        target[2] = max(target[2], self._z)
        return target


def neighbours(ctx: Context, name: str, radius: float) -> list[str]:
    """Registered objects (not fixtures) whose centre lies within ``radius`` of ``name`` in xy."""
    here = ctx.priv.object_pos(name)[:2]
    raw_names = [ctx.priv._ref(n).raw_name for n in ctx.env.object_names]
    return [n for n in raw_names if n != name and n in ctx.env.raw.objects_dict
            and np.linalg.norm(ctx.priv.object_pos(n)[:2] - here) < radius]


def pick_object(ctx: Context, name: str) -> list[Phase]:
    """Turn the fingers, hover high enough to clear tall neighbours (a milk carton next to a
    cream cheese box), descend, close, lift."""
    grasp_z = object_box(ctx, name).top - grasp_for(name, ctx).depth
    tops = [object_box(ctx, n).top for n in neighbours(ctx, name, 0.15)]
    hover = max([0.12] + [t - grasp_z + 0.04 for t in tops])
    grasp = lambda c: grasp_point(c, name)  # noqa: E731
    hover_at = lambda c: grasp(c) + np.array([0.0, 0.0, hover])  # noqa: E731
    lift = max(0.15, hover)
    return [
        turn_fingers(f"heading/{name}", lambda c: squeeze_axis(c, name)),
        Transit(f"transit/{name}", hover_at),
        Approach(f"hover/{name}", hover_at, OPEN, tol=0.012, max_steps=80),
        Approach(f"descend/{name}", grasp, OPEN, tol=0.006, max_steps=50),
        Hold(f"close/{name}", 12, CLOSE),
        ClearOverhead(f"clear/{name}", name),
        MoveTo(f"lift/{name}", relative((0.0, 0.0, lift)), CLOSE, tol=0.02, max_steps=40),
        RetryIf(f"check/{name}", lambda c: not c.priv.is_grasped(name), back_to=f"hover/{name}", max_retries=2),
    ]


def world_boxes(ctx: Context, skip_roots: list[int]) -> list[tuple[np.ndarray, np.ndarray]]:
    """World-axis bounds (lo, hi) of every collision geom outside the robot and the given subtrees."""
    model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    boxes = []
    for g in range(model.ngeom):
        if not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        body = int(model.geom_bodyid[g])
        if body == 0 or (model.body_id2name(body) or "").startswith(("robot0", "gripper0", "mount0")):
            continue
        if any(body == r or _descends_from(model, body, r) for r in skip_roots):
            continue
        corners = data.geom_xpos[g] + (model.geom_aabb[g][:3] + signs * model.geom_aabb[g][3:]) @ data.geom_xmat[g].reshape(3, 3).T
        boxes.append((corners.min(axis=0), corners.max(axis=0)))
    return boxes


def overhead_shift(ctx: Context, name: str, margin: float = 0.02, limit: float = 0.12) -> np.ndarray:
    """Smallest horizontal move that takes a just-grasped object and the hand out from under
    anything hanging over the object (an open drawer above a bowl), or zeros if nothing does."""
    model = ctx.env.raw.sim.model
    root = model.body_name2id(ctx.priv.object_model(name).root_body)
    hand = model.body_name2id(ctx.env.raw.robots[0].gripper.root_body)
    moving = np.concatenate([part_corners(ctx, root).reshape(-1, 3), part_corners(ctx, hand).reshape(-1, 3)])
    lo, hi = moving[:, :2].min(axis=0), moving[:, :2].max(axis=0)
    top = object_box(ctx, name).top
    over = [(b_lo[:2], b_hi[:2]) for b_lo, b_hi in world_boxes(ctx, [root])
            if b_lo[2] > top and np.all(b_lo[:2] < hi) and np.all(b_hi[:2] > lo)]
    if not over:
        return np.zeros(2)

    def clear(shift: np.ndarray) -> bool:
        return not any(np.all(o_lo < hi + shift) and np.all(o_hi > lo + shift) for o_lo, o_hi in over)

    candidates = []
    for o_lo, o_hi in over:
        for axis in (0, 1):
            for amount in (o_hi[axis] - lo[axis] + margin, o_lo[axis] - hi[axis] - margin):
                shift = np.zeros(2)
                shift[axis] = amount
                candidates.append(shift)
    candidates = [c for c in candidates if clear(c) and np.linalg.norm(c) <= limit]
    return min(candidates, key=np.linalg.norm) if candidates else np.zeros(2)


class ClearOverhead(MoveTo):
    """After closing on an object, slide it (2 cm up and sideways) out from under an overhang
    before lifting; finishes at once when nothing hangs over it."""

    def __init__(self, name: str, obj: str) -> None:
        super().__init__(name, np.zeros(3), CLOSE, tol=0.004, max_steps=30)
        self.obj = obj
        self._idle = True

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        shift = overhead_shift(ctx, self.obj)
        self._idle = not shift.any()
        self._fixed = ctx.eef() + np.array([shift[0], shift[1], 0.02])

    def finished(self, ctx: Context) -> bool:
        return self._idle or super().finished(ctx)


def support_of(ctx: Context, target: str) -> tuple[str, np.ndarray, float]:
    """(entity the placed object ends up touching, xy to aim at, height of the lowest floor).

    A region site ('basket_1_contain_region', 'flat_stove_1_cook_region') belongs to its parent
    fixture or object; its floor is at most the site's bottom face. An object target (a plate,
    a bowl) is stood on from its top.
    """
    sites = ctx.env.raw.object_sites_dict
    if target in sites:
        site = ctx.priv.site_pos(target)
        return sites[target].parent_name, site[:2], float(site[2] - abs(sites[target].size[2]))
    return target, ctx.priv.object_pos(target)[:2], object_box(ctx, target).top


def drawer_aim(ctx: Context, name: str, region: str) -> np.ndarray:
    """Where in an open drawer to put ``name`` (xy): as far toward the drawer's front as the
    region allows, since the back of the region is still under the cabinet (or the drawer
    above) and a bowl aimed at the region's centre caught on that edge."""
    drawer = Drawer.of(ctx, region)
    out = drawer.out(ctx)
    site = ctx.env.raw.object_sites_dict[region]
    mat = np.array(ctx.env.raw.sim.data.site_xmat[ctx.env.raw.sim.model.site_name2id(region)]).reshape(3, 3)
    half_region = float(np.abs(mat @ np.asarray(site.size)) @ np.abs(out))
    box = object_box(ctx, name)
    half_obj = float(np.abs(box.rot.T @ out) @ box.half)
    return ctx.priv.site_pos(region)[:2] + out[:2] * max(0.0, half_region - half_obj - 0.008)


class Raise(CarryTo):
    """Lift a held object straight up to height ``z`` before any sideways carry, so that it does
    not sweep diagonally through what stands between (an open drawer's front, a cabinet's side).
    Finishes at once when the object is already within 2 cm of that height."""

    def __init__(self, name: str, obj: str, z: float) -> None:
        super().__init__(name, obj, lambda c: self._goal_point, tol=0.02, max_steps=40)
        self.z = z
        self._goal_point = np.zeros(3)

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        self._goal_point = np.array([*ctx.priv.object_pos(self.obj)[:2], self.z])

    def finished(self, ctx: Context) -> bool:
        return bool(ctx.priv.object_pos(self.obj)[2] > self.z - 0.02)


def place_object(ctx: Context, name: str, target: str, dxy: np.ndarray) -> list[Phase]:
    """Carry ``name`` above ``target``, lower it until it touches the support, let go, back off.

    Lowering stops on contact rather than at a computed height: meshes' collision geometry and
    their visual floors differ by centimetres (a basket's bottom, a drawer's). It also stops when
    the hand is blocked (a finger on a basket's rim): pushing on until the phase times out makes
    the same still state mean "push" and, once, "let go".
    """
    support, _, floor = support_of(ctx, target)
    top = entity_top(ctx, support)
    lift_to = (floor if top is None else top) + (ctx.priv.object_pos(name)[2] - object_box(ctx, name).bottom) + 0.05

    def aim(c: Context) -> tuple[np.ndarray, float]:
        _, xy, floor = support_of(c, target)
        return (drawer_aim(c, name, target) if _is_drawer_region(c, target) else xy + dxy), floor

    def above_target(dz: float):
        def goal(c: Context) -> np.ndarray:
            xy, floor = aim(c)
            return np.array([*xy, max(lift_to, floor) + dz])
        return goal

    def floor_target(c: Context) -> np.ndarray:
        xy, floor = aim(c)
        return np.array([*xy, floor - 0.02])

    return [
        Raise(f"raise/{name}", name, lift_to),
        CarryTo(f"carry/{name}", name, above_target(0.0), tol=0.015, max_steps=120, keep_height=True),
        CarryTo(f"lower/{name}", name, floor_target, tol=0.005, max_steps=60, speed=0.5,
                until=lambda c: landed(c, name, support), stall_steps=3),
        Hold(f"release/{name}", 10, OPEN),
        MoveTo(f"retreat/{name}", relative((0.0, 0.0, 0.10)), OPEN, tol=0.02, max_steps=30),
    ]


# ---------------------------------------------------------------------- into an enclosed container
def enclosure_opening(ctx: Context, target: str) -> np.ndarray | None:
    """For a region inside a fixture with a ceiling (a microwave's heating region): the
    horizontal direction out of its opening; None for open containers, drawers and objects.

    The opening is the side along which a ray from the region's centre leaves the fixture
    without passing through one of its walls.
    """
    sites = ctx.env.raw.object_sites_dict
    if target not in sites or _is_drawer_region(ctx, target) or sites[target].parent_name is None:
        return None
    parent = ctx.env.raw.get_object(sites[target].parent_name)
    if parent is None:
        return None
    model = ctx.env.raw.sim.model
    root = model.body_name2id(parent.root_body)
    centre = ctx.priv.site_pos(target)
    walls = []
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    data = ctx.env.raw.sim.data
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if b != root or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue  # the fixture's own body only: not its door, which swings
        c = data.geom_xpos[g] + (model.geom_aabb[g][:3] + signs * model.geom_aabb[g][3:]) @ data.geom_xmat[g].reshape(3, 3).T
        walls.append((c.min(axis=0), c.max(axis=0)))

    def hits(point: np.ndarray) -> bool:
        return any(np.all(point > lo) and np.all(point < hi) for lo, hi in walls)

    if not hits(centre + np.array([0.0, 0.0, 0.3])) and not any(hits(centre + np.array([0.0, 0.0, dz]))
                                                                for dz in np.linspace(0.01, 0.3, 30)):
        return None  # no ceiling
    for d in (np.array(v, dtype=np.float64) for v in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0))):
        if not any(hits(centre + d * r) for r in np.linspace(0.01, 0.4, 40)):
            return d
    return None


def place_inside(ctx: Context, name: str, target: str, opening: np.ndarray) -> list[Phase]:
    """Slide a held object in through a container's opening at floor height, set it down, back out.

    The aim is just inside the region's boundary on the opening's side, so that the hand holding
    the object's far end (a mug by its handle) stays out in front of the opening, under nothing.
    """
    support = ctx.env.raw.object_sites_dict[target].parent_name
    sites = ctx.env.raw.object_sites_dict
    mat = np.array(ctx.env.raw.sim.data.site_xmat[ctx.env.raw.sim.model.site_name2id(target)]).reshape(3, 3)
    half = np.abs(mat @ np.asarray(sites[target].size))
    box = object_box(ctx, name)
    origin_above_bottom = float(ctx.priv.object_pos(name)[2] - box.bottom)
    floor = floor_under(ctx, support, ctx.priv.site_pos(target))

    def aim(c: Context) -> np.ndarray:
        centre = c.priv.site_pos(target)
        # Depth: 8 mm inside the region's face on the opening's side.
        point = centre + opening * (float(half @ np.abs(opening)) - 0.008)
        point[2] = floor + origin_above_bottom + 0.012
        return point

    def outside(c: Context) -> np.ndarray:
        return aim(c) + opening * 0.15

    return [
        Raise(f"raise/{name}", name, float(aim(ctx)[2]) + 0.03),
        CarryTo(f"carry/{name}", name, outside, tol=0.015, max_steps=120),
        CarryTo(f"insert/{name}", name, aim, tol=0.008, max_steps=60, speed=0.5),
        CarryTo(f"lower/{name}", name, lambda c: aim(c) - np.array([0.0, 0.0, 0.03]), tol=0.005, max_steps=30,
                speed=0.3, until=lambda c: landed(c, name, support)),
        Hold(f"release/{name}", 10, OPEN),
        MoveTo(f"back-out/{name}", relative(tuple(opening * 0.10)), OPEN, tol=0.02, max_steps=30),
    ]


def floor_under(ctx: Context, fixture: str, point: np.ndarray) -> float:
    """Top of the fixture's highest geom under ``point`` below it (a microwave's floor)."""
    model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
    root = model.body_name2id(ctx.env.raw.get_object(fixture).root_body)
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    best = -np.inf
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) != root or not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        c = data.geom_xpos[g] + (model.geom_aabb[g][:3] + signs * model.geom_aabb[g][3:]) @ data.geom_xmat[g].reshape(3, 3).T
        lo, hi = c.min(axis=0), c.max(axis=0)
        if np.all(point[:2] > lo[:2]) and np.all(point[:2] < hi[:2]) and hi[2] < point[2]:
            best = max(best, float(hi[2]))
    return best if np.isfinite(best) else float(point[2])


# ---------------------------------------------------------------------- articulated fixtures
KNOB_ON = 0.6  # LIBERO: a stove is on at knob qpos >= 0.5




def turn_on_stove(stove: str) -> list[Phase]:
    """Grasp the knob's handle bar across its thickness and twist it about +z (position held)."""
    joint = f"{stove}_button"

    def across_handle(ctx: Context) -> np.ndarray:  # the handle runs along the knob's x axis
        return np.array(ctx.env.raw.sim.data.body_xmat[joint_body(ctx, joint)]).reshape(3, 3)[:2, 1]

    def handle(dz: float):
        def target(ctx: Context) -> np.ndarray:
            body = joint_body(ctx, joint)
            top = part_corners(ctx, body)[..., 2].max()
            return np.array([*ctx.env.raw.sim.data.body_xpos[body][:2], top - 0.02 + dz])
        return target

    on = lambda ctx: ctx.priv.joint_qpos(joint) > KNOB_ON  # noqa: E731
    return [
        turn_fingers(f"heading/{stove}", across_handle),
        Approach(f"hover/{stove}", handle(0.08), OPEN, tol=0.01, max_steps=80),
        Approach(f"descend/{stove}", handle(0.0), OPEN, tol=0.006, max_steps=50),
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


def side_by_side(ctx: Context, group: list[str]) -> list[float]:
    """x offsets from a shared target's centre for several objects put on it: 6 cm apart, or
    further if their footprints along x need it (two moka pots, 8.2 cm wide, collided at 6 cm)."""
    widths = [float(np.abs(object_box(ctx, n).rot[0]) @ object_box(ctx, n).half) for n in group]
    xs = [0.0]
    for a, b in zip(widths, widths[1:]):
        xs.append(xs[-1] + max(0.06, a + b + 0.008))
    return [x - (xs[0] + xs[-1]) / 2 for x in xs]


def plan_for_goal(ctx: Context) -> list[Phase]:
    """Phases that make every goal predicate true, skipping those already true at reset."""
    goal = sorted(ctx.priv.goal_predicates(), key=lambda p: _ORDER[p[0]])
    # Several objects onto one target stand side by side along x instead of on top of each other.
    placements: dict[str, list[str]] = {}
    for op, *args in goal:
        if op in ("in", "on"):
            placements.setdefault(args[1], []).append(args[0])

    phases: list[Phase] = []
    for predicate in goal:
        if ctx.priv.eval_predicate(predicate):
            continue
        op, *args = predicate
        if op in ("in", "on"):
            name, target = args
            if _is_drawer_region(ctx, target) and not ctx.priv.eval_predicate(["open", target]):
                phases += open_drawer(target)
            group = placements[target]
            dx = 0.0 if len(group) == 1 else side_by_side(ctx, group)[group.index(name)]
            opening = enclosure_opening(ctx, target)
            if opening is not None:
                ctx.memory[f"by-handle/{name}"] = category(name) in HANDLE_GRASPS
                phases += pick_object(ctx, name) + place_inside(ctx, name, target, opening)
            else:
                phases += pick_object(ctx, name) + place_object(ctx, name, target, np.array([dx, 0.0]))
        elif op == "open":
            phases += open_drawer(args[0])
        elif op == "close" and _is_drawer_region(ctx, args[0]):
            phases += close_drawer(args[0])
        elif op == "close":
            phases += close_door(args[0])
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
    # Drawers are named by their region; a door is closed by its fixture's name ('close microwave_1');
    # opening a door has no skill.
    if any(p[0] == "open" and not p[1].endswith("_region") for p in goal):
        return None
    return WaypointExpert(plan_for_goal, name=f"libero_long_goal:{task_spec.name}")
