"""Typed, self-validating run configurations: the one way to configure a flow.

The CLI, YAML files and the benchmark suite all build these; each validates itself in
``__post_init__`` with a message that says what to change.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from agentic_vla.config import check_choices, choices, non_negative_int, positive_int
from agentic_vla.envs import OBS_MODES, EnvConfig, get_task
from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig
from agentic_vla.policy.training import TrainConfig
from agentic_vla.policy.temporal_ensemble import check_coeff


# The suggestion recipe (docs/lge.md), `agentic-vla sft --suggestions`: perturbed demos with this
# many counterfactual branch points per demo, and this share of training samples given their
# hindsight suggestion.
SUGGESTION_BRANCHES = 2
SUGGESTION_FRACTION = 0.5


def default_run_dir(kind: str) -> str:
    return str(Path("runs") / f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}")


def _check_tasks(tasks: list[str], what: str) -> list[str]:
    if not tasks:
        raise ConfigError(f"{what}.tasks is empty: name at least one task (see `agentic-vla tasks`)")
    return [get_task(t).name for t in tasks]  # raises UnknownTaskError listing what exists


@dataclass
class SFTRunConfig:
    """Pre-train the base policy on scripted-expert demos of ``tasks``."""

    tasks: list[str]  # task names to collect demos of and train on (see `agentic-vla tasks`)
    demos_per_task: int = 50  # expert demos per task (1 is the paper's one-shot setting)
    seeds: list[int] = field(default_factory=lambda: [0])  # one policy is trained per seed (default: 0)
    run_dir: str = field(default_factory=lambda: default_run_dir("sft"))  # output folder (default runs/sft-<time>)
    data_dir: str = "data/demos"  # expert demo cache, reused when present (shared with `agentic-vla collect`)
    obs_mode: str = field(default="lowdim", metadata=choices(OBS_MODES))  # lowdim: poses and proprioception; camera: images too
    image_size: int = 84  # camera image side in pixels (obs_mode camera)
    policy: dict = field(default_factory=dict)  # TinyVLAConfig fields (or another policy's, with "type")
    # behaviour cloning (TrainConfig): gradient steps, demo steps per batch and AdamW learning rate
    train: TrainConfig = field(default_factory=TrainConfig)
    collect_workers: int | None = None  # processes collecting demos (None: the collector's default)
    # PerturbationConfig fields (agentic_vla.experts.perturb; {} for its defaults): collect perturbed
    # expert demos (detours, DART noise) so that suggestions can be learnt; None: plain demos.
    perturbation: dict | None = None
    # DAggerConfig fields (agentic_vla.policy.dagger; {} for its defaults): after cloning the demos,
    # rounds of the policy's own episodes labelled by the scripted expert; None: demos only.
    dagger: dict | None = None

    def __post_init__(self) -> None:
        self.tasks = _check_tasks(self.tasks, "SFTRunConfig")
        if self.dagger is not None:
            from dataclasses import asdict

            from agentic_vla.policy.dagger import DAggerConfig

            if not isinstance(self.dagger, dict):
                raise ConfigError(f"SFTRunConfig.dagger must be a dict of DAggerConfig fields (or None), got {self.dagger!r}")
            unknown = sorted(set(self.dagger) - set(DAggerConfig.__dataclass_fields__))
            if unknown:
                raise ConfigError(f"SFTRunConfig.dagger: unknown DAggerConfig field(s) {unknown}; known: "
                                  f"{sorted(DAggerConfig.__dataclass_fields__)}")
            self.dagger = asdict(DAggerConfig(**self.dagger))
        if self.perturbation is not None:
            from agentic_vla.experts.perturb import PerturbationConfig

            if not isinstance(self.perturbation, dict):
                raise ConfigError("SFTRunConfig.perturbation must be a dict of PerturbationConfig fields (or None), "
                                  f"got {self.perturbation!r}")
            self.perturbation = PerturbationConfig.from_dict(self.perturbation).to_dict()
        positive_int(self.demos_per_task, "SFTRunConfig.demos_per_task", unit="1 is the one-shot setting")
        if not self.seeds:
            raise ConfigError("SFTRunConfig.seeds is empty: give at least one training seed")
        if isinstance(self.train, dict):
            self.train = TrainConfig(**self.train)
        check_choices(self)
        EnvConfig(obs_mode=self.obs_mode, image_size=self.image_size)  # validates both
        if self.obs_mode == "camera":
            self.policy = {"use_images": True, **self.policy}
        if self.policy.get("type", TinyVLAConfig.type) == TinyVLAConfig.type:
            TinyVLAConfig.from_dict(self.policy)  # raises a ConfigError naming the bad field

    def checkpoint_dir(self, seed: int) -> str:
        return str(Path(self.run_dir) / "checkpoints" / f"seed{seed}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class EvalRunConfig:
    """Evaluate one checkpoint per seed on ``tasks``; report mean and std over the checkpoints."""

    checkpoints: list[str]  # policy folders (config.json + model.safetensors), one per seed
    tasks: list[str]  # task names (see `agentic-vla tasks`)
    episodes: int = 50  # episodes per task and checkpoint, as in the paper
    run_dir: str = field(default_factory=lambda: default_run_dir("eval"))  # output folder (default runs/eval-<time>)
    obs_mode: str = field(default="lowdim", metadata=choices(OBS_MODES))  # lowdim: poses and proprioception; camera: images too
    image_size: int = 84  # camera image side in pixels (obs_mode camera)
    workers: int = 0  # environment worker processes (0: in-process)
    greedy: bool = True  # greedy decoding; False (CLI: --sample): sample actions at temperature 1
    max_steps: int | None = None  # override the tasks' episode length (smoke tests, benchmarks)
    # ACT's temporal ensembling, e.g. 0.01: the policy is asked every step and the weighted mean of
    # the chunks covering it runs (agentic_vla.policy.temporal_ensemble); None: chunks as trained.
    temporal_ensemble: float | None = None

    def __post_init__(self) -> None:
        self.tasks = _check_tasks(self.tasks, "EvalRunConfig")
        if self.temporal_ensemble is not None:
            check_coeff(self.temporal_ensemble)
        if not self.checkpoints:
            raise ConfigError("EvalRunConfig.checkpoints is empty: pass a policy folder written by `agentic-vla sft`")
        for checkpoint in self.checkpoints:
            if not (Path(checkpoint) / "config.json").is_file():
                raise ConfigError(f"{checkpoint} is not a policy checkpoint (no config.json inside)")
        positive_int(self.episodes, "EvalRunConfig.episodes")
        non_negative_int(self.workers, "EvalRunConfig.workers", zero="runs the environments in-process")
        check_choices(self)
        self.env_config()

    def env_config(self) -> EnvConfig:
        return EnvConfig(obs_mode=self.obs_mode, image_size=self.image_size, max_steps=self.max_steps)

    def to_dict(self) -> dict:
        return asdict(self)
