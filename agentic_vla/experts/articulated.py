"""Skills for LIBERO's articulated fixtures: cabinet drawers (slide joints) and hinged doors.

Geometry measured in the simulator (``wooden_cabinet`` and ``white_cabinet`` share it):

- A drawer's handle is a bar 1.6 x 1.6 cm in section and 8.8 cm long, running across the drawer
  2.7 cm in front of its face, on two posts 6.5 cm apart; the gap behind the bar is 1.6 cm deep.
  Handles of stacked drawers are 7 cm apart in height, and the bottom one is ~4 cm above the table.
- The slide is damped (damping 50), opens toward negative qpos (range [-0.16, 0.01]).
- The Panda hand (collision box in the gripper-site frame) spans +-10 cm along the finger axis,
  +-3.2 cm across it, and 2.6-12.4 cm behind the site; the fingers reach 1.2 cm past it.

So a hand pointing down cannot reach a lower drawer's handle (the drawer above is in the way)
and, pushing one shut, runs into the handle above. Both skills therefore turn the gripper:

- opening: fingers vertical, closing on the bar's 1.6 cm height, then pulling straight out;
- closing: the hand leaning back 45 degrees from pointing down, fingers along the bar, the closed
  fingertips pushing the bar straight in (the hand stays clear of the handle above).

Afterwards the gripper turns back to point down at the heading it had before, so pick-and-place
phases that follow need not know a drawer was handled.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from typing import Callable

from agentic_vla.experts.primitives import (
    CLOSE, OPEN, Context, Hold, MoveTo, Phase, SetHeading, Target, _descends_from, axis_rotation, mat_to_rotvec,
    orientation_action, position_action, relative, resolve,
)


class MoveTurn(Phase):
    """Move to a target while turning, rate-limited, to the orientation ``rotation(ctx)`` (taken
    at the start, then held by later phases): the turn between pointing down and pointing into
    a cabinet happens on the way there instead of on the spot.

    Done when the turn is complete within ``rot_tol`` radians and the gripper within ``tol`` of
    the target.
    """

    def __init__(self, name: str, target: Target, rotation: Callable[[Context], np.ndarray],
                 gripper: float = OPEN, tol: float = 0.015, rot_tol: float = 0.08, rate: float = 0.15,
                 max_steps: int = 60) -> None:
        super().__init__(name, max_steps)
        self.target, self.rotation, self.gripper = target, rotation, gripper
        self.tol, self.rot_tol, self.rate = tol, rot_tol, rate
        self._start_rot = np.eye(3)
        self._axis = np.array([0.0, 0.0, 1.0])
        self._angle = 0.0
        self._commanded = 0.0

    def start(self, ctx: Context) -> None:
        super().start(ctx)
        self._start_rot = ctx.target_rot
        goal = self.rotation(ctx)
        rotvec = mat_to_rotvec(goal @ self._start_rot.T)
        self._angle = float(np.linalg.norm(rotvec))
        self._axis = rotvec / self._angle if self._angle > 1e-9 else np.array([0.0, 0.0, 1.0])
        self._commanded = 0.0
        ctx.target_rot = goal

    def finished(self, ctx: Context) -> bool:
        turned = self._commanded >= self._angle - 1e-9 and \
            float(np.linalg.norm(mat_to_rotvec(ctx.target_rot @ ctx.eef_rot().T))) < self.rot_tol
        return turned and float(np.linalg.norm(resolve(self.target, ctx) - ctx.eef())) < self.tol

    def action(self, ctx: Context) -> np.ndarray:
        self._commanded = min(self._angle, self._commanded + self.rate)
        a = np.zeros(7)
        a[:3] = position_action(ctx.eef(), resolve(self.target, ctx))
        a[3:6] = orientation_action(ctx.eef_rot(), axis_rotation(self._axis, self._commanded) @ self._start_rot)
        a[6] = self.gripper
        return a


# ---------------------------------------------------------------------- geometry from the simulator
def part_corners(ctx: Context, body: int) -> np.ndarray:
    """World corners (8 per geom, shape (n, 8, 3)) of the collision-geom boxes of one body's subtree.

    For fixture parts (a drawer, a knob) that are not registered objects, so ``object_box`` does
    not apply to them.
    """
    model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    boxes = []
    for g in range(model.ngeom):
        b = int(model.geom_bodyid[g])
        if not (model.geom_contype[g] or model.geom_conaffinity[g]):
            continue
        if b != body and not _descends_from(model, b, body):
            continue
        rot = data.geom_xmat[g].reshape(3, 3)
        boxes.append(data.geom_xpos[g] + (model.geom_aabb[g][:3] + signs * model.geom_aabb[g][3:]) @ rot.T)
    return np.stack(boxes)


def joint_body(ctx: Context, joint: str) -> int:
    model = ctx.env.raw.sim.model
    return int(model.jnt_bodyid[model.joint_name2id(joint)])


def facing(approach: np.ndarray, fingers: np.ndarray) -> np.ndarray:
    """Gripper orientation with its approach axis along ``approach`` and fingers opening along
    ``fingers`` (both unit, orthogonal): columns are the gripper's x, y, z axes in the world."""
    return np.stack([fingers, np.cross(approach, fingers), approach], axis=1)


def nearest(rotations: list[np.ndarray], current: np.ndarray) -> np.ndarray:
    """Of equivalent orientations (the hand is symmetric under a half turn), the smallest turn away."""
    return min(rotations, key=lambda r: float(np.linalg.norm(mat_to_rotvec(r @ current.T))))


# ---------------------------------------------------------------------- drawers
@dataclass(frozen=True)
class Drawer:
    """A cabinet drawer behind a region name like 'wooden_cabinet_1_top_region'."""

    joint: str
    body: int

    @staticmethod
    def of(ctx: Context, region: str) -> "Drawer":
        joint = ctx.env.raw.object_sites_dict[region].joints[0]
        return Drawer(joint, joint_body(ctx, joint))

    def out(self, ctx: Context) -> np.ndarray:
        """Horizontal world direction the drawer slides to open (LIBERO's open toward negative qpos)."""
        model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
        axis = np.array(data.body_xmat[self.body]).reshape(3, 3) @ model.jnt_axis[model.joint_name2id(self.joint)]
        out = -np.array([axis[0], axis[1], 0.0])
        return out / np.linalg.norm(out)

    def handle(self, ctx: Context) -> np.ndarray:
        """Centre of the handle bar: the drawer's geom that sticks out furthest along ``out``."""
        centres = part_corners(ctx, self.body).mean(axis=1)
        return centres[int(np.argmax(centres @ self.out(ctx)))]

    def qpos(self, ctx: Context) -> float:
        return ctx.priv.joint_qpos(self.joint)


DRAWER_OPEN, DRAWER_SHUT = -0.15, 0.003  # LIBERO: open below -0.14, closed above 0.0
BAR_HALF = 0.008  # half thickness of a handle bar
FINGER_REACH = 0.012  # fingertips ahead of the gripper site


def _remember_down(key: str) -> SetHeading:
    """Zero-step phase storing the orientation held before a drawer is handled."""
    def keep(ctx: Context) -> np.ndarray:
        ctx.memory[key] = ctx.target_rot
        return ctx.target_rot
    return SetHeading(f"{key}/keep", keep)


def _point_into(region: str, fingers_vertical: bool):
    """Orientation pointing horizontally into the cabinet, fingers vertical or along the bar."""
    def rotation(ctx: Context) -> np.ndarray:
        out = Drawer.of(ctx, region).out(ctx)
        along = np.cross(np.array([0.0, 0.0, 1.0]), out)
        base = np.array([0.0, 0.0, 1.0]) if fingers_vertical else along
        return nearest([facing(-out, s * base) for s in (1.0, -1.0)], ctx.target_rot)
    return rotation


def _near_handle(region: str, ahead: float, dz: float = 0.0):
    """A point ``ahead`` metres in front of the handle bar's centre (along ``out``), ``dz`` above."""
    def target(ctx: Context) -> np.ndarray:
        drawer = Drawer.of(ctx, region)
        return drawer.handle(ctx) + drawer.out(ctx) * ahead + np.array([0.0, 0.0, dz])
    return target


def _slide(region: str, sign: float, dz: float = 0.0):
    """A target running ahead of the hand along the slide (sign +1 pulls out, -1 pushes in), at the
    handle's height and in line with it: only the slide's own direction is left free."""
    def target(ctx: Context) -> np.ndarray:
        drawer = Drawer.of(ctx, region)
        out, handle, eef = drawer.out(ctx), drawer.handle(ctx), ctx.eef()
        along = (eef - handle) @ out
        return handle + out * (along + sign * 0.05) + np.array([0.0, 0.0, dz])
    return target


def _above_drawer(region: str, ahead: float, clearance: float = 0.06):
    """In front of the handle and ``clearance`` above the drawer's top: from there the hand turns
    back down and later moves leave the drawer alone (an open drawer sticks out 16 cm)."""
    def target(ctx: Context) -> np.ndarray:
        drawer = Drawer.of(ctx, region)
        point = drawer.handle(ctx) + drawer.out(ctx) * ahead
        point[2] = part_corners(ctx, drawer.body)[..., 2].max() + clearance
        return point
    return target


def _rise_and_turn_back(region: str, key: str, gripper: float) -> MoveTurn:
    return MoveTurn(f"rise/{region}", _above_drawer(region, 0.12), lambda ctx: ctx.memory[key], gripper,
                    tol=0.03, max_steps=40)


def open_drawer(region: str) -> list[Phase]:
    """Point into the cabinet with the fingers vertical, close them on the handle bar, pull it out."""
    key = f"drawer/{region}"
    pulled = lambda ctx: Drawer.of(ctx, region).qpos(ctx) < DRAWER_OPEN  # noqa: E731
    return [
        _remember_down(key),
        MoveTurn(f"stage/{region}", _near_handle(region, 0.10), _point_into(region, fingers_vertical=True),
                 OPEN, max_steps=80),
        # Stops when the bar blocks the hand too, rather than pushing on it until the phase times out.
        MoveTo(f"reach/{region}", _near_handle(region, -0.004), OPEN, tol=0.008, max_steps=30, stall_steps=3),
        Hold(f"grip/{region}", 12, CLOSE),
        MoveTo(f"pull/{region}", _slide(region, +1.0), CLOSE, max_steps=80, speed=0.8, until=pulled),
        # Opening while backing off: the fingers still dragging the bar only pull it to its stop.
        MoveTo(f"back-off/{region}", _near_handle(region, 0.08), OPEN, tol=0.02, max_steps=30),
        _rise_and_turn_back(region, key, OPEN),
    ]


def _point_down_into(region: str, pitch: float):
    """Orientation pointing ``pitch`` radians from straight down toward the cabinet, fingers along the bar."""
    def rotation(ctx: Context) -> np.ndarray:
        out = Drawer.of(ctx, region).out(ctx)
        along = np.cross(np.array([0.0, 0.0, 1.0]), out)
        approach = -np.cos(pitch) * np.array([0.0, 0.0, 1.0]) - np.sin(pitch) * out
        return nearest([facing(approach, s * along) for s in (1.0, -1.0)], ctx.target_rot)
    return rotation


PUSH_PITCH = np.pi / 4


def close_drawer(region: str) -> list[Phase]:
    """Push the handle bar in with the closed fingertips until the drawer is shut.

    The hand leans back at 45 degrees, fingers along the bar: pointing straight down it would
    meet the handle of the drawer above before this one is shut, and pointing horizontally the
    forearm swings out beside the hand (into a wine rack next to the cabinet).
    """
    key = f"drawer/{region}"
    shut = lambda ctx: Drawer.of(ctx, region).qpos(ctx) > DRAWER_SHUT  # noqa: E731
    # Fingertips on the middle of the bar's front face.
    ahead = BAR_HALF + FINGER_REACH * np.sin(PUSH_PITCH)
    up = FINGER_REACH * np.cos(PUSH_PITCH)
    return [
        _remember_down(key),
        MoveTurn(f"stage/{region}", _near_handle(region, 0.08, up + 0.04), _point_down_into(region, PUSH_PITCH),
                 CLOSE, max_steps=80),
        MoveTo(f"line-up/{region}", _near_handle(region, ahead + 0.03, up), CLOSE, tol=0.008, max_steps=40),
        MoveTo(f"push/{region}", _slide(region, -1.0, up), CLOSE, max_steps=80, speed=0.6, until=shut),
        MoveTo(f"back-off/{region}", _near_handle(region, 0.08, up + 0.04), CLOSE, tol=0.02, max_steps=30),
        _rise_and_turn_back(region, key, CLOSE),
    ]


# ---------------------------------------------------------------------- hinged doors (microwave)
@dataclass(frozen=True)
class Door:
    """A door on a vertical hinge (LIBERO's microwave: joint range [-2.094, 0], closed at 0)."""

    joint: str
    body: int

    @staticmethod
    def of(ctx: Context, fixture: str) -> "Door":
        model = ctx.env.raw.sim.model
        for j in range(model.njnt):
            name = model.joint_id2name(j) or ""
            if name.startswith(fixture) and model.jnt_type[j] == 3:  # a hinge of this fixture
                return Door(name, int(model.jnt_bodyid[j]))
        raise KeyError(f"{fixture} has no hinge joint")

    def hinge(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """(anchor point, unit axis oriented so that turning about it closes the door)."""
        model, data = ctx.env.raw.sim.model, ctx.env.raw.sim.data
        j = model.joint_name2id(self.joint)
        lo, hi = model.jnt_range[j]
        axis = np.array(data.xaxis[j])
        # The door is shut at the end of its range nearer 0 (LIBERO: closed above -0.005).
        return np.array(data.xanchor[j]), axis if abs(hi) < abs(lo) else -axis

    def qpos(self, ctx: Context) -> float:
        return ctx.priv.joint_qpos(self.joint)

    def panel(self, ctx: Context) -> np.ndarray:
        """Corners (8, 3) of the door's largest collision geom, its panel (not the handle)."""
        corners = part_corners(ctx, self.body)
        return corners[int(np.argmax([np.prod(np.ptp(c, axis=0)) for c in corners]))]


DOOR_SHUT = -0.003  # LIBERO's microwave: closed above -0.005
DOOR_RADIUS = 0.15  # where along the door the fingertips push (clear of the handle at its free end)
DOOR_LEAD = 0.3  # rad: the hand aims this far ahead of the door along the closing arc


def _door_frame(ctx: Context, fixture: str, lead: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """(contact point, closing direction there, hinge axis, outer-face offset, door top) with
    the door turned ``lead`` radians further shut than it is now."""
    door = Door.of(ctx, fixture)
    anchor, axis = door.hinge(ctx)
    panel = door.panel(ctx)
    rel = panel - anchor
    rel[:, 2] = 0.0
    # The door's direction from its hinge: toward the panel's centre, horizontally.
    u = rel.mean(axis=0)
    u = u / np.linalg.norm(u)
    t = np.cross(axis, u)  # the way the door moves when it shuts
    face = float(np.max(rel @ -t))  # the panel's outer face, in front of the hinge line
    pts = panel
    turn = axis_rotation(axis, lead)
    return anchor + turn @ (u * DOOR_RADIUS), turn @ t, axis, face, float(pts[:, 2].max())


def _door_push_point(fixture: str, standoff: float, lead: float, dz: float = 0.0):
    """Where the gripper site goes: ``standoff`` outside the door's outer face at the contact
    radius (turned ``lead`` ahead), just below the door's top edge so the hand passes over it."""
    def target(ctx: Context) -> np.ndarray:
        point, t, _, face, top = _door_frame(ctx, fixture, lead)
        p = point - t * (face + FINGER_HALF + standoff)
        p[2] = top - 0.015 + dz
        return p
    return target


FINGER_HALF = 0.011  # half thickness of the closed fingers across the hand


def close_door(fixture: str) -> list[Phase]:
    """Swing a hinged door shut: closed fingertips against the door's outer face just below its
    top edge (the hand, 2.6 cm above the fingertips' base, clears the door and the cabinet top),
    then follow the door's arc, always aiming a little ahead of where the door is."""
    door_shut = lambda ctx: Door.of(ctx, fixture).qpos(ctx) > DOOR_SHUT  # noqa: E731

    def heading(ctx: Context) -> np.ndarray:  # fingers along the door panel: the hand's thin side pushes
        _, t, _, _, _ = _door_frame(ctx, fixture)
        u = np.cross(t, np.array([0.0, 0.0, 1.0]))
        return nearest([facing(np.array([0.0, 0.0, -1.0]), s * u / np.linalg.norm(u)) for s in (1.0, -1.0)],
                       ctx.target_rot)

    return [
        Hold(f"fist/{fixture}", 10, CLOSE),
        # Straight up first: on the way over, the hand must not meet the open door's top edge.
        MoveTo(f"up/{fixture}", lambda ctx: np.array([*ctx.memory.setdefault(f"up-from/{fixture}", ctx.eef())[:2],
                                                      _door_frame(ctx, fixture)[4] + 0.10]),
               CLOSE, tol=0.02, max_steps=30),
        MoveTurn(f"above/{fixture}", _door_push_point(fixture, 0.02, 0.0, 0.12), heading, CLOSE, tol=0.02,
                 max_steps=80),
        MoveTo(f"down/{fixture}", _door_push_point(fixture, 0.02, 0.0), CLOSE, tol=0.01, max_steps=40),
        MoveTo(f"swing/{fixture}", _door_push_point(fixture, 0.0, DOOR_LEAD), CLOSE, max_steps=100, speed=0.6,
               until=door_shut),
        MoveTo(f"leave/{fixture}", relative((0.0, 0.0, 0.08)), CLOSE, tol=0.02, max_steps=20),
    ]
