"""Scripted experts that solve tasks from privileged simulator state (demonstrations for SFT).

``expert_for(task)`` returns an expert or None; ``run_expert_episode`` rolls it out and records a
``Demo``. ``agentic_vla.experts.primitives`` holds the waypoint phases the experts are built from.
"""

from agentic_vla.experts.base import ExpertEpisode, ScriptedExpert, expert_for, has_expert, run_expert_episode

# Bumped whenever an expert's behaviour changes, so that demo files written by an older one are
# collected again instead of reused (tasks/collect.py). 2: finger Holds end when the fingers stop.
# 3: wrist turns capped at ROT_SPEED while holding a heading; near-square boxes gripped along the
# side that needs the smaller turn. 4: a release lasts until squeezing fingers have opened; lowering
# onto a support, descending to a grasp and reaching a drawer handle stop when the hand is blocked.
# 5: robosuite's pick-and-place goal keeps half the object's room in its compartment from the walls.
# 6: and its release is 5 cm above the compartment floor (was 3).
EXPERT_VERSION = 6

__all__ = ["EXPERT_VERSION", "ExpertEpisode", "ScriptedExpert", "expert_for", "has_expert", "run_expert_episode"]
