"""Progress critics: per-sub-goal progress in [0, 1] for Adaptive Reward Synthesis.

See ``agentic_vla.critics.protocol`` for the contract, ``state_progress`` for the embedded
privileged-state critic (a stand-in for VLAC).
"""

from agentic_vla.critics.protocol import (
    BUILTIN_CRITICS,
    CriticConfig,
    CriticContext,
    ProgressCritic,
    ProgressMonitor,
    ProgressTrace,
    check_progress,
    make_critic,
)
from agentic_vla.critics.state_progress import StateCriticConfig, StateProgressCritic

__all__ = [
    "BUILTIN_CRITICS",
    "CriticConfig",
    "CriticContext",
    "ProgressCritic",
    "ProgressMonitor",
    "ProgressTrace",
    "StateCriticConfig",
    "StateProgressCritic",
    "check_progress",
    "make_critic",
]
