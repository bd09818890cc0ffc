"""``AdaptRunConfig``: the typed configuration of the ``adapt`` flow (Algorithm 1 on one task).

Every ablation and control of the paper is a field here, so that each is a run of the same flow:

* rewards, ``reward.kind``: ``ars`` (the method), ``binary`` (SimpleVLA-RL), ``progress`` (no
  sub-goal weights); sub-goal weighting controls ``uniform`` (equal weights), ``fixed_schedule``
  (a hand-set curriculum) and ``learning_progress`` (learning-progress sampling), see
  ``agentic_vla/rl/rewards.py``;
* exploration: ``explorer=None`` (--no-lge); ``intrinsic="rnd"`` or ``"icm"`` adds an RND or ICM
  bonus (``intrinsic_coef`` x bonus) to the trajectory reward *in place of* LGE. Both at once is
  refused with a ConfigError (pass ``explorer=None`` / --no-lge): the controls compare exploration
  methods, and silently dropping an explorer the user set would make a run that is not the one
  asked for;
* memory: ``use_memory=False`` (--no-em), ``retrieval="random"`` (random instead of similarity);
* the progress critic the dense rewards read, ``critic`` (a ``CriticConfig`` or its dict);
* where rollouts run, ``rollout_backend`` ("local": this process's ``RolloutEngine``; "dask":
  ``flows.dask_rollouts.submit_rollouts`` on the cluster at ``dask_address``).

This class is the one source of ``agentic-vla adapt``: each field's comment is its documentation
and the help of the option that sets it (``agentic_vla/cli/adapt_cmd.py`` names the flags;
``tests/cli/test_config_options.py`` checks that the two agree). Choices live in the fields'
metadata. Two choices made here rather than in the CLI:

* ``workers`` defaults to one per core (``None``), what the CLI always did and what a user
  running one adaptation expects; code that wants the environments in-process passes 0.
* "a sub-goal is achieved" has one threshold, ``reward.success_threshold``: the explorer's
  ``achieved_threshold`` is derived from it, and a different one is refused.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from agentic_vla.config import check_choices, choices, coerce_fields, from_dict, non_negative_int, positive_ints
from agentic_vla.critics import CriticConfig
from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.decomposers import DecomposerConfig
from agentic_vla.envs import CONTROLS, OBS_MODES, EnvConfig, get_task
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

    task: str  # task name (see `agentic-vla tasks`)
    base_checkpoint: str  # base policy folder, e.g. written by `agentic-vla sft` (any ``policy.save``)
    # output folder (default runs/adapt-<time>); started again with the same folder, a run resumes
    # where it stopped
    run_dir: str = field(default_factory=lambda: default_run_dir("adapt"))
    memory: str = "runs/memory"  # Experience Memory store folder
    iterations: int = 10  # GRPO iterations
    grpo: GRPOConfig = field(default_factory=GRPOConfig)  # the GRPO update and its batch
    # the trajectory reward, by kind: ars: the method; binary: SimpleVLA-RL (ablation); progress:
    # no sub-goal weights (ablation); sub-goal weighting controls: uniform (equal weights),
    # fixed_schedule (hand-set curriculum over the iterations), learning_progress (learning-progress
    # sampling)
    reward: RewardConfig = field(default_factory=RewardConfig)
    # ARS sub-goals, by backend: rule (embedded parser), llm (OpenAI-compatible server, falls back
    # to rule with a warning), none / fixed3 (the paper's baselines)
    decomposer: DecomposerConfig = field(default_factory=DecomposerConfig)
    # LGE's exploration critic, by kind: scene (embedded, privileged state; stand-in for a VLM) or
    # vlm (OpenAI-compatible vision server, e.g. Qwen3-VL, falling back to scene); None (CLI:
    # --no-lge): no language-guided exploration (ablation)
    explorer: ExplorationConfig | None = field(default_factory=ExplorationConfig)
    use_memory: bool = True  # False (CLI: --no-em): no experience memory, no warm start, no insertion (ablation)
    # how the warm start picks memory entries: similarity (the method) or random (k random entries
    # mixed uniformly, a control)
    retrieval: str = field(default="similarity", metadata=choices(RETRIEVALS))
    k: int = 3  # neighbours mixed by the warm start
    tau: float = 0.1  # softmax temperature over the neighbours' cosine similarities
    eval_episodes: int = 50  # evaluation episodes before and after, as in the paper
    # Where LIBERO's GRPO groups start: "sampled", fresh placements drawn by LIBERO's own sampler
    # from seeds no evaluation uses, so all 50 fixed states stay for evaluation and none is trained
    # on; "all" 50 fixed states (the evaluation's trials use them too, as in SimpleVLA-RL); or
    # "held_out", the fixed states the evaluation does not use (needs eval_episodes < 50).
    # Robosuite tasks always draw placements from seeds below the evaluation's.
    train_states: str = field(default="sampled", metadata=choices(TRAIN_STATES))
    eval_before: bool = True  # evaluate the starting (warm-started) policy too; False (CLI: --no-eval-before): skip it
    # store the adapted policy in the memory only if its success rate is at least this: a policy
    # that never succeeded carries no evidence of having learnt the task and would dilute a later
    # warm start
    insert_threshold: float = 0.1
    # environment worker processes for rollouts and evaluation; None (the default): one per core,
    # what a user running one adaptation expects; 0: in-process
    workers: int | None = None
    max_steps: int | None = None  # override the task's episode length (smoke tests, benchmarks)
    # environment control step: native (the compiled OSC controller) or robosuite (robosuite's own
    # Python step, the reference: same trajectories, slower)
    control: str = field(default="native", metadata=choices(CONTROLS))
    # what the policy observes: lowdim (object poses and proprioception) or camera (images too, for
    # image policies such as hf_vla); rollouts and evaluation use the same
    obs_mode: str = field(default="lowdim", metadata=choices(OBS_MODES))
    image_size: int = 84  # camera images: pixels per side (obs_mode camera)
    seed: int = 0  # seed of the run's rollouts, evaluation and update
    # progress critic of the dense rewards (unused by binary rewards): state (the privileged-state
    # stand-in for VLAC), learned (option path=DIR), http (option url=...), see docs/critics.md;
    # or 'package.module:Class'
    critic: CriticConfig = field(default_factory=lambda: CriticConfig("state"))
    # exploration control in place of LGE: an RND or ICM bonus added to the trajectory reward
    # (needs explorer=None, CLI: --no-lge)
    intrinsic: str = field(default="none", metadata=choices(INTRINSICS))
    # R = R_ext + intrinsic_coef x bonus; bonuses are normalised by their running std (about 1),
    # so 0.1 makes the bonus a tie-breaker next to ARS rewards of 0..1 per sub-goal
    intrinsic_coef: float = 0.1
    # local: worker processes on this machine; dask: rollout groups on a Dask cluster
    # (flows/dask_rollouts.py); a scaling option, not a paper control
    rollout_backend: str = field(default="local", metadata=choices(ROLLOUT_BACKENDS))
    # Dask scheduler address, e.g. tcp://127.0.0.1:8786 (with rollout_backend dask; None: the
    # module's default)
    dask_address: str | None = None

    @classmethod
    def from_dict(cls, data: dict) -> "AdaptRunConfig":
        """From a mapping of fields (YAML, adapt_config.json); nested configs may be mappings too."""
        return from_dict(cls, data)

    def __post_init__(self) -> None:
        self.task = get_task(self.task).name  # raises UnknownTaskError listing what exists
        if not (Path(self.base_checkpoint) / "config.json").is_file():
            raise ConfigError(f"AdaptRunConfig.base_checkpoint={self.base_checkpoint} is not a policy checkpoint "
                              "(no config.json inside): pass a folder written by `agentic-vla sft`")
        coerce_fields(self)  # mappings given to grpo, reward, decomposer, explorer, critic
        if self.explorer is not None and self.explorer.kind == "none":
            self.explorer = None
        if not isinstance(self.critic, CriticConfig):
            raise ConfigError(f"AdaptRunConfig.critic must be a CriticConfig or a dict with 'kind' and 'options', "
                              f"got {self.critic!r}")
        if self.critic.kind == "http":  # before the config is recorded anywhere: no key in its URL or api_key_env
            from agentic_vla.critics.http_progress import HTTPProgressCritic
            HTTPProgressCritic.check_options(self.critic.options)
        self._derive_achieved_threshold()
        check_choices(self)  # retrieval, train_states, control, intrinsic, rollout_backend
        if self.intrinsic != "none" and self.explorer is not None:
            raise ConfigError(f"AdaptRunConfig.intrinsic={self.intrinsic!r} replaces language-guided exploration: "
                              "pass explorer=None (CLI: --no-lge) to run the intrinsic-bonus control")
        if isinstance(self.intrinsic_coef, bool) or not isinstance(self.intrinsic_coef, (int, float)) \
                or not self.intrinsic_coef >= 0:
            raise ConfigError(f"AdaptRunConfig.intrinsic_coef must be a number >= 0, got {self.intrinsic_coef!r}")
        if self.dask_address is not None:
            if self.rollout_backend != "dask":
                raise ConfigError("AdaptRunConfig.dask_address is only read with rollout_backend='dask': "
                                  "set rollout_backend='dask' (CLI: --rollout-backend dask) or drop the address")
            if not isinstance(self.dask_address, str) or not self.dask_address.strip() \
                    or any(c.isspace() for c in self.dask_address):
                raise ConfigError(f"AdaptRunConfig.dask_address must be a scheduler address such as "
                                  f"'tcp://127.0.0.1:8786', got {self.dask_address!r}")
        positive_ints(self, "iterations", "eval_episodes", "k")
        n_states = get_task(self.task).n_init_states
        if self.train_states == "held_out" and n_states is not None and self.eval_episodes >= n_states:
            raise ConfigError(f"AdaptRunConfig.train_states='held_out' needs eval_episodes < {n_states} (the task's "
                              f"initial states), got {self.eval_episodes}: evaluate on fewer states or train on 'sampled'")
        if not self.tau > 0:
            raise ConfigError(f"AdaptRunConfig.tau must be a positive temperature, got {self.tau}")
        if not 0.0 <= self.insert_threshold <= 1.0:
            raise ConfigError(f"AdaptRunConfig.insert_threshold is a success rate in [0, 1], got {self.insert_threshold}")
        if self.workers is None:  # resolved now, so that the run folder records what ran
            from agentic_vla.rollout import default_workers

            self.workers = default_workers()
        non_negative_int(self.workers, "AdaptRunConfig.workers", zero="runs the environments in-process")
        self.env_config()  # validates max_steps and control

    def _derive_achieved_threshold(self) -> None:
        """The explorer asks about the first sub-goal not yet achieved, by the reward's measure."""
        if self.explorer is None:
            return
        standalone = ExplorationConfig.__dataclass_fields__["achieved_threshold"].default
        if self.explorer.achieved_threshold not in (standalone, self.reward.success_threshold):
            raise ConfigError(f"AdaptRunConfig.explorer.achieved_threshold={self.explorer.achieved_threshold} differs "
                              f"from reward.success_threshold={self.reward.success_threshold}: a run has one threshold "
                              "for an achieved sub-goal, set reward.success_threshold only")
        if self.explorer.achieved_threshold != self.reward.success_threshold:
            self.explorer = replace(self.explorer, achieved_threshold=self.reward.success_threshold)

    def env_config(self) -> EnvConfig:
        return EnvConfig(max_steps=self.max_steps, control=self.control, obs_mode=self.obs_mode,
                         image_size=self.image_size)

    @property
    def instruction(self) -> str:
        return get_task(self.task).instruction

    def api_key_envs(self) -> list[tuple[str, str]]:
        """(variable name, the option that names it) for every model server this run calls."""
        out = []
        if self.decomposer.backend == "llm":
            out.append((self.decomposer.api_key_env, "--api-key-env"))
        if self.explorer is not None and self.explorer.kind == "vlm":
            out.append((self.explorer.client.api_key_env, "--api-key-env"))
        if self.critic.kind == "http":
            out.append((self.critic.options.get("api_key_env"), "--critic-option api_key_env"))
        return [(name, option) for name, option in out if name]

    def to_dict(self) -> dict:
        return asdict(self)
