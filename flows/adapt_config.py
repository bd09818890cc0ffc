"""``AdaptRunConfig``: the typed configuration of the ``adapt`` flow (Algorithm 1 on one task).

Every ablation and control of the paper is a field here, so that each is a run of the same flow:

* rewards, ``reward.kind``: ``ars`` (the method), ``binary`` (SimpleVLA-RL), ``progress`` (no
  sub-goal weights); sub-goal weighting controls ``uniform`` (equal weights), ``fixed_schedule``
  (a hand-set curriculum) and ``learning_progress`` (learning-progress sampling), see
  ``tasks/reward.py``;
* exploration: ``explorer=None`` (--no-lge); ``intrinsic="rnd"`` or ``"icm"`` adds an RND or ICM
  bonus (``intrinsic_coef`` x bonus) to the trajectory reward *in place of* LGE. Both at once is
  refused with a ConfigError (pass ``explorer=None`` / --no-lge): the controls compare exploration
  methods, and silently dropping an explorer the user set would make a run that is not the one
  asked for;
* memory: ``use_memory=False`` (--no-em), ``retrieval="random"`` (random instead of similarity);
* the progress critic the dense rewards read, ``critic`` (a ``CriticConfig`` or its dict);
* where rollouts run, ``rollout_backend`` ("local": this process's ``RolloutEngine``; "dask":
  ``flows.dask_rollouts.submit_rollouts`` on the cluster at ``dask_address``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

from agentic_vla.critics import CriticConfig
from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.decomposers import DecomposerConfig
from agentic_vla.envs import EnvConfig, get_task
from agentic_vla.errors import ConfigError
from agentic_vla.rl.rewards import RewardConfig
from agentic_vla.rl.update import GRPOConfig
from flows.config import default_run_dir

RETRIEVALS = ("similarity", "random")
TRAIN_STATES = ("sampled", "all", "held_out")
INTRINSICS = ("none", "rnd", "icm")
ROLLOUT_BACKENDS = ("local", "dask")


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
    # Where LIBERO's GRPO groups start: "sampled", fresh placements drawn by LIBERO's own sampler
    # from seeds no evaluation uses, so all 50 fixed states stay for evaluation and none is trained
    # on; "all" 50 fixed states (the evaluation's trials use them too, as in SimpleVLA-RL); or
    # "held_out", the fixed states the evaluation does not use (needs eval_episodes < 50).
    # Robosuite tasks always draw placements from seeds below the evaluation's.
    train_states: str = "sampled"
    eval_before: bool = True  # also evaluate the starting (warm-started) policy
    # Stored only when the adapted success rate is at least this: a policy that never succeeded
    # carries no evidence of having learnt the task and would only dilute a later warm start.
    insert_threshold: float = 0.1
    workers: int = 0  # environment worker processes for rollouts and evaluation (0: in-process)
    max_steps: int | None = None  # override the task's episode length (smoke tests, benchmarks)
    control: str = "native"  # EnvConfig.control: "native" (compiled controller) or "robosuite" (reference)
    seed: int = 0
    # The progress critic of the dense rewards (unused by reward.kind="binary"): "state" is the
    # embedded privileged-state stand-in for VLAC; see agentic_vla.critics for the other kinds.
    critic: CriticConfig = field(default_factory=lambda: CriticConfig("state"))
    intrinsic: str = "none"  # "none" | "rnd" | "icm": an exploration bonus in place of LGE (control)
    # R = R_ext + intrinsic_coef * bonus; bonuses are normalised by their running std (about 1),
    # so 0.1 makes the bonus a tie-breaker next to ARS rewards of 0..1 per sub-goal.
    intrinsic_coef: float = 0.1
    rollout_backend: str = "local"  # "local" | "dask"
    dask_address: str | None = None  # scheduler address for rollout_backend="dask" (None: the module's default)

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
        if isinstance(self.critic, dict):
            self.critic = CriticConfig(**self.critic)
        if not isinstance(self.critic, CriticConfig):
            raise ConfigError(f"AdaptRunConfig.critic must be a CriticConfig or a dict with 'kind' and 'options', "
                              f"got {self.critic!r}")
        if self.critic.kind == "http":  # before the config is recorded anywhere: no key in its URL or api_key_env
            from agentic_vla.critics.http_progress import HTTPProgressCritic
            HTTPProgressCritic.check_options(self.critic.options)
        if self.intrinsic not in INTRINSICS:
            raise ConfigError(f"AdaptRunConfig.intrinsic must be one of {', '.join(INTRINSICS)}, got {self.intrinsic!r}")
        if self.intrinsic != "none" and self.explorer is not None:
            raise ConfigError(f"AdaptRunConfig.intrinsic={self.intrinsic!r} replaces language-guided exploration: "
                              "pass explorer=None (CLI: --no-lge) to run the intrinsic-bonus control")
        if isinstance(self.intrinsic_coef, bool) or not isinstance(self.intrinsic_coef, (int, float)) \
                or not self.intrinsic_coef >= 0:
            raise ConfigError(f"AdaptRunConfig.intrinsic_coef must be a number >= 0, got {self.intrinsic_coef!r}")
        if self.rollout_backend not in ROLLOUT_BACKENDS:
            raise ConfigError(f"AdaptRunConfig.rollout_backend must be one of {', '.join(ROLLOUT_BACKENDS)}, "
                              f"got {self.rollout_backend!r}")
        if self.dask_address is not None:
            if self.rollout_backend != "dask":
                raise ConfigError("AdaptRunConfig.dask_address is only read with rollout_backend='dask': "
                                  "set rollout_backend='dask' (CLI: --rollout-backend dask) or drop the address")
            if not isinstance(self.dask_address, str) or not self.dask_address.strip() \
                    or any(c.isspace() for c in self.dask_address):
                raise ConfigError(f"AdaptRunConfig.dask_address must be a scheduler address such as "
                                  f"'tcp://127.0.0.1:8786', got {self.dask_address!r}")
        for name in ("iterations", "eval_episodes", "k"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ConfigError(f"AdaptRunConfig.{name} must be a positive integer, got {value!r}")
        if self.train_states not in TRAIN_STATES:
            raise ConfigError(f"AdaptRunConfig.train_states must be one of {', '.join(TRAIN_STATES)}, "
                              f"got {self.train_states!r}")
        n_states = get_task(self.task).n_init_states
        if self.train_states == "held_out" and n_states is not None and self.eval_episodes >= n_states:
            raise ConfigError(f"AdaptRunConfig.train_states='held_out' needs eval_episodes < {n_states} (the task's "
                              f"initial states), got {self.eval_episodes}: evaluate on fewer states or train on 'sampled'")
        if self.retrieval not in RETRIEVALS:
            raise ConfigError(f"AdaptRunConfig.retrieval must be one of {', '.join(RETRIEVALS)}, got {self.retrieval!r}")
        if not self.tau > 0:
            raise ConfigError(f"AdaptRunConfig.tau must be a positive temperature, got {self.tau}")
        if not 0.0 <= self.insert_threshold <= 1.0:
            raise ConfigError(f"AdaptRunConfig.insert_threshold is a success rate in [0, 1], got {self.insert_threshold}")
        if self.workers < 0:
            raise ConfigError("AdaptRunConfig.workers must be >= 0 (0 runs the environments in-process)")
        self.env_config()  # validates max_steps and control

    def env_config(self) -> EnvConfig:
        return EnvConfig(max_steps=self.max_steps, control=self.control)

    @property
    def instruction(self) -> str:
        return get_task(self.task).instruction

    def to_dict(self) -> dict:
        return asdict(self)
