"""Language-conditioned manipulation tasks over robosuite and LIBERO behind one interface."""

from agentic_vla.envs.base import CONTROLS, OBS_MODES, EnvConfig, ManipulationEnv, TaskSpec, validate_instruction
from agentic_vla.envs.registry import get_task, list_tasks, make_env

__all__ = ["CONTROLS", "OBS_MODES", "EnvConfig", "ManipulationEnv", "TaskSpec", "get_task", "list_tasks", "make_env", "validate_instruction"]
