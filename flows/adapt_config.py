"""``AdaptRunConfig``: the typed configuration of the ``adapt`` flow (Algorithm 1 on one task).

Every ablation and control of the paper is a field here, so that each is a run of the same flow:
``reward.kind`` (binary | progress | ars | uniform), ``explorer=None`` (--no-lge),
``use_memory=False`` (--no-em) and ``retrieval="random"`` (random instead of similarity retrieval).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.decomposers import DecomposerConfig
from agentic_vla.envs import EnvConfig, get_task
from agentic_vla.errors import ConfigError
from flows.config import default_run_dir
from tasks.reward import RewardConfig
from tasks.update import GRPOConfig

RETRIEVALS = ("similarity", "random")


@dataclass
class AdaptRunConfig:
    """Adapt the policy in ``base_checkpoint`` to ``task`` online, reading from and writing to ``memory``."""

    task: str
    base_checkpoint: str  # a policy folder written by `agentic-vla sft` (or any ``policy.save``)
    run_dir: str = field(default_factory=lambda: default_run_dir("adapt"))
    memory: str = "runs/memory"  # the Experience Memory store folder
    iterations: int = 10
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    decomposer: DecomposerConfig = field(default_factory=DecomposerConfig)
    explorer: ExplorationConfig | None = field(default_factory=ExplorationConfig)  # None: --no-lge
    use_memory: bool = True  # False (--no-em): neither warm start from the memory nor write to it
    retrieval: str = "similarity"  # "random": k random entries, uniform weights (control)
    k: int = 3  # neighbours mixed by the warm start
    tau: float = 0.1  # softmax temperature over the neighbours' cosine similarities
    eval_episodes: int = 50  # per evaluation, as in the paper
    eval_before: bool = True  # also evaluate the starting (warm-started) policy
    # Stored only when the adapted success rate is at least this: a policy that never succeeded
    # carries no evidence of having learnt the task and would only dilute a later warm start.
    insert_threshold: float = 0.1
    workers: int = 0  # environment worker processes for rollouts and evaluation (0: in-process)
    max_steps: int | None = None  # override the task's episode length (smoke tests, benchmarks)
    seed: int = 0

    def __post_init__(self) -> None:
        self.task = get_task(self.task).name  # raises UnknownTaskError listing what exists
        if not (Path(self.base_checkpoint) / "config.json").is_file():
            raise ConfigError(f"AdaptRunConfig.base_checkpoint={self.base_checkpoint} is not a policy checkpoint "
                              "(no config.json inside): pass a folder written by `agentic-vla sft`")
        for name, kind in (("grpo", GRPOConfig), ("reward", RewardConfig), ("decomposer", DecomposerConfig)):
            if isinstance(getattr(self, name), dict):
                setattr(self, name, kind(**getattr(self, name)))
        if isinstance(self.explorer, dict):
            self.explorer = ExplorationConfig(**self.explorer)
        if self.explorer is not None and self.explorer.kind == "none":
            self.explorer = None
        for name in ("iterations", "eval_episodes", "k"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"AdaptRunConfig.{name} must be a positive integer, got {value!r}")
        if self.retrieval not in RETRIEVALS:
            raise ConfigError(f"AdaptRunConfig.retrieval must be one of {', '.join(RETRIEVALS)}, got {self.retrieval!r}")
        if not self.tau > 0:
            raise ConfigError(f"AdaptRunConfig.tau must be a positive temperature, got {self.tau}")
        if not 0.0 <= self.insert_threshold <= 1.0:
            raise ConfigError(f"AdaptRunConfig.insert_threshold is a success rate in [0, 1], got {self.insert_threshold}")
        if self.workers < 0:
            raise ConfigError("AdaptRunConfig.workers must be >= 0 (0 runs the environments in-process)")
        self.env_config()  # validates max_steps

    def env_config(self) -> EnvConfig:
        return EnvConfig(max_steps=self.max_steps)

    @property
    def instruction(self) -> str:
        return get_task(self.task).instruction

    def to_dict(self) -> dict:
        return asdict(self)
