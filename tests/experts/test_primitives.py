"""Pure geometry of the scripted experts' primitives (no simulator)."""

import numpy as np

from agentic_vla.experts.primitives import ObjectBox, down_rot, grip_axis, orientation_action, rot_z


def _box(yaw: float, half_x: float, half_y: float) -> ObjectBox:
    return ObjectBox(center=np.zeros(3), half=np.array([half_x, half_y, 0.02]), rot=rot_z(yaw))


def _heading(axis: np.ndarray) -> float:
    return float(np.arctan2(axis[1], axis[0]))


def _turn(axis: np.ndarray, yaw: float) -> float:
    return abs((_heading(axis) - yaw + np.pi / 2) % np.pi - np.pi / 2)


def test_a_near_square_box_is_gripped_along_whichever_side_needs_the_smaller_turn():
    # Lift's cube: the x side a millimetre thinner, the body turned 60 degrees from the hand
    box = _box(np.radians(60), 0.020, 0.021)
    axis = grip_axis(box, current_yaw=0.0)
    assert _turn(axis, 0.0) <= np.pi / 4 + 1e-9  # never more than an eighth of a turn
    assert _turn(axis, np.radians(-30)) < 1e-6  # the body's y axis, at -30 (= 150) degrees
    # the same scene with the other side a millimetre thinner asks for the same turn
    assert np.isclose(_turn(grip_axis(_box(np.radians(60), 0.021, 0.020), 0.0), 0.0), _turn(axis, 0.0))


def test_a_box_with_a_clear_thin_side_is_still_gripped_across_it():
    box = _box(np.radians(60), 0.010, 0.030)  # a milk carton's footprint: the thin side must go between the fingers
    axis = grip_axis(box, current_yaw=0.0)
    assert np.allclose(np.abs(axis), np.abs(box.rot[:2, 0]))
    assert _turn(axis, 0.0) > np.pi / 4  # even though the other side would need less turning


def test_a_capped_turn_keeps_its_axis_and_an_uncapped_one_clips_per_component_as_before():
    current = down_rot(0.0)
    target = rot_z(0.8) @ rot_z(0.0) @ current  # a large yaw error
    capped = orientation_action(current, target, speed=0.3)
    assert np.isclose(np.abs(capped).max(), 0.3)
    full = orientation_action(current, target)
    assert np.isclose(np.abs(full).max(), 1.0)
    direction = lambda v: v / np.linalg.norm(v)  # noqa: E731
    assert np.allclose(direction(capped), direction(3.0 * np.array([0, 0, 0.8])), atol=1e-6)
    small = rot_z(0.05) @ current
    assert np.allclose(orientation_action(current, small, speed=0.3), orientation_action(current, small))


class _StubContext:
    """What Hold and MoveTo read: the gripper position, the finger joints, an action."""

    def __init__(self, eef, gaps):
        self._eef, self._gaps, self.steps = [np.asarray(p, dtype=float) for p in eef], list(gaps), 0
        self.priv = self

    def eef(self):
        return self._eef[min(self.steps, len(self._eef) - 1)]

    def gripper_qpos(self):
        gap = self._gaps[min(self.steps, len(self._gaps) - 1)]
        return np.array([gap / 2, -gap / 2])

    def action(self, target, gripper, *args, **kwargs):
        self.steps += 1
        return np.zeros(7)


def _run(phase, ctx, limit=100):
    phase.start(ctx)
    n = 0
    while phase.step(ctx) is not None and n < limit:
        n += 1
    return n


def test_a_release_lasts_until_squeezing_fingers_have_opened_not_just_three_still_steps():
    from agentic_vla.experts.primitives import OPEN, Hold

    # fingers on a can: still for 5 steps after the command (robosuite's ramp), then open and stop
    gaps = [0.064] * 6 + [0.066, 0.071, 0.077, 0.080, 0.080, 0.080]
    steps = _run(Hold("release", 20, OPEN), _StubContext([[0, 0, 0.5]], gaps))
    assert 9 <= steps <= 11
    # fingers that never move (already open) end at the ramp's length, not the full timer
    assert _run(Hold("release", 20, OPEN), _StubContext([[0, 0, 0.5]], [0.08])) == 8


def test_a_move_with_stall_steps_ends_when_blocked_and_one_without_runs_to_its_timeout():
    from agentic_vla.experts.primitives import MoveTo

    down = [0.0, 0.0, 0.40]
    path = [[0, 0, 0.50], [0, 0, 0.494], [0, 0, 0.488], [0, 0, 0.483]] + [[0, 0, 0.482]] * 60  # lands on a rim
    assert _run(MoveTo("lower", down, max_steps=50, stall_steps=3), _StubContext(path, [0.06])) == 6
    assert _run(MoveTo("lower", down, max_steps=50), _StubContext(path, [0.06])) == 50
