"""Scripted experts that solve tasks from privileged simulator state (demonstrations for SFT).

``expert_for(task)`` returns an expert or None; ``run_expert_episode`` rolls it out and records a
``Demo``. ``agentic_vla.experts.primitives`` holds the waypoint phases the experts are built from.
"""

from agentic_vla.experts.base import ExpertEpisode, ScriptedExpert, expert_for, has_expert, run_expert_episode

__all__ = ["ExpertEpisode", "ScriptedExpert", "expert_for", "has_expert", "run_expert_episode"]
