"""Progress critics: per-sub-goal progress in [0, 1] for Adaptive Reward Synthesis.

See ``agentic_vla.critics.protocol`` for the contract, ``state_progress`` for the embedded
privileged-state critic (a stand-in for VLAC), ``learned_progress`` for the demo-trained,
observation-only critic, ``http_progress`` for a VLAC-style server, and ``exploration`` for the
exploration critics of Language-Guided Exploration.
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
from agentic_vla.critics.learned_progress import LearnedCriticConfig, LearnedProgressCritic, train_progress_critic
from agentic_vla.critics.http_progress import HTTPCriticConfig, HTTPProgressCritic
from agentic_vla.critics.exploration import (
    ExplorationConfig,
    SceneCritic,
    VLMExplorationCritic,
    suggestion_probability,
)

__all__ = [
    "BUILTIN_CRITICS",
    "CriticConfig",
    "CriticContext",
    "ExplorationConfig",
    "HTTPCriticConfig",
    "HTTPProgressCritic",
    "LearnedCriticConfig",
    "LearnedProgressCritic",
    "ProgressCritic",
    "ProgressMonitor",
    "ProgressTrace",
    "SceneCritic",
    "StateCriticConfig",
    "StateProgressCritic",
    "VLMExplorationCritic",
    "check_progress",
    "make_critic",
    "suggestion_probability",
    "train_progress_critic",
]
