"""Flow ``demo``: the README's main job, the paper's cross-task setting at CPU scale.

    collect expert demos + SFT on the pre-training tasks (sub-flow ``sft``)
      -> adapt the base to a NEW task with the full method (sub-flow ``adapt``: ARS reward,
         LGE on, Experience Memory on: decompose -> warm start -> GRPO iterations -> evaluate
         before and after -> insert into the memory)
      -> summary: success before -> after, memory entry, where to look in the UI

Why these defaults (``DemoConfig``; the measurements behind them are in docs/recipe.md and
results/demo/, not here):

* Pre-training on the nine other LIBERO-Object tasks (0-3 and 5-9, 5 expert demos each) and
  adapting to ``libero_object/4`` ("pick up the ketchup and place it in the basket"), of which the
  base never saw a demo. Same suite, same pick-and-place-in-the-basket skill, another object: the
  paper's cross-task setting. TinyVLA scores objects by the similarity of their names to the
  instruction, and nine instruction-object pairs teach that mapping where a few let it memorise;
  a base that never succeeds would leave GRPO only ARS's dense progress to climb. With a demo of
  the new task itself (the one-shot setting) the base would leave nothing to adapt.
* The recipe's operating point (docs/recipe.md): 3000 SFT steps, 20 GRPO iterations of 4 groups x
  8 rollouts at rollout temperature 0.5 (so that sampled rollouts succeed about as often as the
  greedy policy), episodes capped at ``max_steps=240`` of LIBERO's 280 (above the expert's episode
  length on this task), and 50 evaluation episodes before and after (all 50 fixed initial states,
  the paper's protocol). results/demo/demo_seeds.md has one measured run per seed, with its wall
  time on 2 cores.

Evaluation protocol (what the success numbers mean): the environment's own success check, greedy
decoding, the new task's fixed LIBERO initial states ``0..eval_episodes-1`` (all 50 by default),
the same states before and after. The pre-training demos come from other tasks, so no demo shares
a scene with the evaluation, and the GRPO groups start only from fresh placements drawn by
LIBERO's own placement sampler (the distribution the 50 fixed states come from) with seeds from
``SAMPLED_STATE_OFFSET`` on (``train_states="sampled"``), never from one of the 50 fixed states,
so success after adaptation is measured on scenes training never started from; the summary
lists the training states (sampled-placement seeds) and their overlap with evaluation
(``train_init_states``, ``train_eval_overlap``: empty unless ``train_states="all"``).

LGE needs a base trained to follow suggestions: a base pre-trained on plain demos ignores them
(results/suggestions/), so the adapt flow turns LGE off for it and says so
(``"lge"`` in the summary). ``suggestions=True`` (CLI ``--suggestions``) pre-trains with the recipe
that makes it follow them, at the cost described at the field.

The memory is a fresh store in ``run_dir/memory`` by default, so that one demo does not warm-start
from another and "before" is the base policy's success; the retrieval is then a cold start, and
the adapted policy is inserted when it reaches ``insert_threshold``. Pass ``memory`` (CLI
``--memory``) to share a store between runs: a later run on a similar instruction warm-starts from
this one's entry. The base is not registered with ``MemoryStore.register_base``: the ``adapt``
flow stores whole state dicts (no ``base=``), so a registered base would only be an unreferenced
blob.

Embedded stand-ins throughout, labelled as such: TinyVLA (not OpenVLA-OFT), the rule decomposer
(not an LLM), the privileged-state progress critic (stand-in for VLAC) and the scene critic
(stand-in for a VLM). The numbers are the stand-ins', not the paper's.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from agentic_vla.config import check_choices, choices, non_negative_int, positive_ints
from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.envs import EnvConfig, get_task
from agentic_vla.errors import ConfigError
from agentic_vla.progress import RunProgress, closing_summary, success_line, ui_lines
from agentic_vla.rl.rewards import RewardConfig
from agentic_vla.rl.update import GRPOConfig
from agentic_vla.stats import gain_summary, wilson_interval
from agentic_vla.policy.training import TrainConfig
from flows.adapt import adapt_flow, training_init_states, training_states_record  # noqa: F401 (re-exported)
from flows.adapt_config import TRAIN_STATES, AdaptRunConfig
from flows.config import SUGGESTION_BRANCHES, SUGGESTION_FRACTION, SFTRunConfig, default_run_dir
from flows.sft import sft_flow
from tasks.artifacts import publish_markdown
from tasks.evaluate import evaluation_init_states

PRETRAIN_TASKS = [f"libero_object/{i}" for i in (0, 1, 2, 3, 5, 6, 7, 8, 9)]
NEW_TASK = "libero_object/4"
DEFAULT_UI_URL = "http://127.0.0.1:4200"
# What to open in the UI's Artifacts tab, in reading order (keys the sub-flows publish).
UI_ARTIFACTS = {
    "adapt-subgoals": "sub-goals the ARS reward scores (rule decomposer)",
    "retrieved-neighbours": "Experience Memory retrieval: neighbours and mixing weights, or the cold start",
    "capability-curves": "capabilities c_k and weights w_k per sub-goal over the iterations",
    "training-curves": "reward and success of the training rollouts per iteration",
    "suggestions-sample": "language-guided exploration: suggestions the policy acted on",
    "adapt-metrics": "per iteration: reward, success, GRPO losses, entropy",
    "memory-insertion": "what was stored in the memory, or why not",
    "demo-summary": "this summary",
}


@dataclass
class DemoConfig:
    """Pre-train on ``pretrain_tasks``, then adapt to the new ``task`` with the full method."""

    # pre-training tasks (default libero_object/0-3 and 5-9)
    pretrain_tasks: list[str] = field(default_factory=lambda: list(PRETRAIN_TASKS))
    task: str = NEW_TASK  # the new task to adapt to: no demos of it are collected
    demos_per_task: int = 5  # expert demos per pre-training task
    sft_steps: int = 3000  # SFT gradient steps
    # pre-training's position noise in metres (TrainConfig.position_noise; docs/recipe.md measures it)
    position_noise: float = TrainConfig.position_noise
    iterations: int = 20  # GRPO iterations on the new task
    group_size: int = 8  # rollouts per initial state (GRPO group)
    batch_size: int = 32  # rollouts per iteration: batch_size / group_size groups
    temperature: float = 0.5  # rollout sampling temperature of the GRPO iterations (GRPOConfig.temperature)
    eval_episodes: int = 50  # evaluation episodes before and after, on the fixed initial states 0..eval_episodes-1
    max_steps: int | None = 240  # episode cap for rollouts and evaluation (None: the task's own)
    workers: int = 2  # environment worker processes (0: in-process)
    insert_threshold: float = 0.1  # store the adapted policy only at this success rate or more
    memory: str | None = None  # Experience Memory store (None: run_dir/memory, a fresh one)
    run_dir: str = field(default_factory=lambda: default_run_dir("demo"))  # output folder (default runs/demo-<time>)
    data_dir: str = "data/demos"  # expert demo cache shared with `agentic-vla collect`
    # pre-train with the suggestion recipe (perturbed demos with counterfactual branches, hindsight
    # relabelled; docs/lge.md) so that LGE's suggestions change the policy's actions; slower
    # collection, and off by default (results/demo/demo_job_suggestions.md says why)
    suggestions: bool = False
    # where GRPO groups start (AdaptRunConfig.train_states): sampled, fresh placements, never an
    # evaluation state
    train_states: str = field(default="sampled", metadata=choices(TRAIN_STATES))
    seed: int = 0  # seed of pre-training, rollouts and evaluation

    def __post_init__(self) -> None:
        if not self.pretrain_tasks:
            raise ConfigError("DemoConfig.pretrain_tasks is empty: name at least one task to pre-train on")
        self.pretrain_tasks = [get_task(t).name for t in self.pretrain_tasks]  # UnknownTaskError lists them
        self.task = get_task(self.task).name
        if self.task in self.pretrain_tasks:
            raise ConfigError(f"DemoConfig.task={self.task} is also a pre-training task: the demo adapts to a task "
                              "the base has no demos of; drop it from pretrain_tasks or pick another task")
        positive_ints(self, "demos_per_task", "sft_steps", "iterations", "group_size", "batch_size", "eval_episodes")
        if not self.position_noise >= 0:
            raise ConfigError(f"DemoConfig.position_noise is a noise std in metres, >= 0 (0: none); "
                              f"got {self.position_noise}")
        non_negative_int(self.workers, "DemoConfig.workers", zero="runs the environments in-process")
        check_choices(self)
        if not 0.0 <= self.insert_threshold <= 1.0:
            raise ConfigError(f"DemoConfig.insert_threshold is a success rate in [0, 1], got {self.insert_threshold}")
        self.grpo_config()  # group_size >= 2, batch_size a multiple of it
        EnvConfig(max_steps=self.max_steps)  # validates the cap

    @classmethod
    def quick(cls, **overrides) -> "DemoConfig":
        """The CI smoke: every stage runs, in about a minute; the numbers mean nothing. The insertion
        threshold is 0 so that the memory write runs too (16-step episodes never succeed)."""
        settings = dict(pretrain_tasks=["libero_object/0"], demos_per_task=2, sft_steps=20, iterations=1,
                        group_size=2, batch_size=4, max_steps=16, eval_episodes=2, insert_threshold=0.0)
        return cls(**{**settings, **overrides})

    @property
    def memory_path(self) -> str:
        return self.memory or str(Path(self.run_dir) / "memory")

    def grpo_config(self) -> GRPOConfig:
        return GRPOConfig(group_size=self.group_size, batch_size=self.batch_size, temperature=self.temperature)

    def sft_config(self) -> SFTRunConfig:
        return SFTRunConfig(tasks=self.pretrain_tasks, demos_per_task=self.demos_per_task, seeds=[self.seed],
                            run_dir=str(Path(self.run_dir) / "sft"), data_dir=self.data_dir,
                            train=TrainConfig(steps=self.sft_steps, seed=self.seed, position_noise=self.position_noise,
                                              suggestion_fraction=SUGGESTION_FRACTION if self.suggestions else 0.0),
                            perturbation={"branches": SUGGESTION_BRANCHES} if self.suggestions else None,
                            collect_workers=self.workers or None)

    def adapt_config(self, base_checkpoint: str) -> AdaptRunConfig:
        """The full method: ARS reward, scene-critic LGE, Experience Memory retrieval and insertion."""
        return AdaptRunConfig(task=self.task, base_checkpoint=base_checkpoint, run_dir=str(Path(self.run_dir) / "adapt"),
                              memory=self.memory_path, iterations=self.iterations, grpo=self.grpo_config(),
                              reward=RewardConfig(kind="ars"), explorer=ExplorationConfig(kind="scene"),
                              use_memory=True, eval_episodes=self.eval_episodes, eval_before=True,
                              insert_threshold=self.insert_threshold, workers=self.workers,
                              max_steps=self.max_steps, train_states=self.train_states, seed=self.seed)

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------- plain functions
def ui_pointers(ui_url: str, flow_runs: dict[str, str], flow_run_id: str | None = None) -> dict:
    return {"url": ui_url, "flow_runs": flow_runs, "artifacts": dict(UI_ARTIFACTS), "flow_run_id": flow_run_id}


def build_summary(config: DemoConfig, sft: dict, adapt: dict, stages: dict[str, float], ui: dict) -> dict:
    """The job's result in one dict: what was learnt from what, success before -> after, the memory."""
    # The adapt flow records what its groups started from; recomputed (the same seeded draw) for a
    # result written before it did.
    states = {k: adapt[k] for k in ("train_states", "train_init_states", "train_eval_overlap") if k in adapt} \
        or training_states_record(config.adapt_config(sft["checkpoints"][0]))
    return {
        "pretrain_tasks": config.pretrain_tasks,
        "demos_per_task": config.demos_per_task,
        "task": config.task,
        "instruction": get_task(config.task).instruction,
        "base_checkpoint": sft["checkpoints"][0],
        "success_before": adapt.get("success_before"),
        "success_after": adapt["success_after"],
        **success_intervals(adapt.get("success_before"), adapt["success_after"], config.eval_episodes),
        "eval_episodes": config.eval_episodes,
        "seed": config.seed,
        "lge": adapt.get("lge", "on"),
        "eval_init_states": evaluation_init_states(config.task, config.eval_episodes),
        "train_states": states["train_states"],
        "train_init_states": states["train_init_states"],
        "train_eval_overlap": states["train_eval_overlap"],
        "iterations": config.iterations,
        "rollouts_per_iteration": config.batch_size,
        "max_steps": config.max_steps,
        "subgoals": [s["text"] for s in adapt["subgoals"]],
        "retrieval": adapt.get("retrieval"),
        "memory_entry": adapt["memory_entry"],
        "memory": adapt["memory"],  # the insertion's reason: stored as entry N, or why not
        "memory_store": str(Path(config.memory_path).resolve()),
        "run_dir": str(Path(config.run_dir).resolve()),
        "stages_s": {k: round(v, 1) for k, v in stages.items()},
        "ui": ui,
        "stand_ins": "TinyVLA policy (not OpenVLA-OFT), rule decomposer (not an LLM), privileged-state progress "
                     "critic (stand-in for VLAC), scene critic (stand-in for a VLM)",
    }


def success_intervals(before: float | None, after: float, n: int) -> dict:
    """95% Wilson intervals of both rates and Newcombe's interval of the gain; the gain is a verdict
    ("higher"/"lower") only when that interval excludes zero, else "within"."""
    k_after = round(after * n)
    out = {"success_after_ci95": list(wilson_interval(k_after, n))}
    if before is not None:
        k_before = round(before * n)
        gain = gain_summary(k_after, n, k_before, n)
        out.update({"success_before_ci95": list(wilson_interval(k_before, n)), "gain": after - before,
                    "gain_ci95": list(gain["ci95"]), "gain_verdict": gain["verdict"]})
    return out


def format_summary(summary: dict) -> str:
    """The lines the CLI prints at the end (also the ``demo-summary`` artifact): what was learnt
    from what, then the closing summary every long command prints (``agentic_vla.progress``)."""
    n = summary["eval_episodes"]
    ui = summary["ui"]
    success = (success_line(summary["success_before"], summary["success_after"], n,
                            f", fixed initial states 0..{n - 1}, the environment's own check")
               + (f"  [training groups also started from evaluation states {summary['train_eval_overlap']}]"
                  if summary["train_eval_overlap"] else ""))
    context = [
        f"pre-trained on {', '.join(summary['pretrain_tasks'])} ({summary['demos_per_task']} expert demos each)",
        f"adapted to the new task {summary['task']}: \"{summary['instruction']}\" "
        f"({summary['iterations']} GRPO iterations x {summary['rollouts_per_iteration']} rollouts, "
        f"episodes capped at {summary['max_steps'] or 'the task length'} steps)",
    ]
    return closing_summary(
        None, context=context, success=success, stages=summary["stages_s"], run_dir=summary["run_dir"],
        memory=summary["memory"], memory_entry=summary["memory_entry"], memory_store=summary["memory_store"],
        ui=ui_lines(ui["url"], ui.get("flow_run_id"), ui["flow_runs"]["demo"], list(ui["artifacts"]),
                    sub_runs=ui["flow_runs"]),
        extra=[f"embedded stand-ins: {summary['stand_ins']}"])


def current_ui_url() -> str:
    """The UI of the server this process reports to (the test harness runs its own)."""
    from prefect.settings import get_current_settings

    from ops.prefect_server import ui_url

    api_url = get_current_settings().api.url
    return ui_url(api_url.rstrip("/")) if api_url else DEFAULT_UI_URL


# ---------------------------------------------------------------------- flow
@task(name="demo-summary", cache_policy=NO_CACHE)
def publish_summary_task(summary: dict, path: str) -> None:
    Path(path).write_text(json.dumps(summary, indent=2))
    publish_markdown("```\n" + format_summary(summary) + "\n```", "demo-summary",
                     "demo: success before -> after on the new task, memory entry, where to look")


@flow(name="demo", log_prints=True)
def demo_flow(config: DemoConfig) -> dict:
    from prefect.runtime import flow_run

    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    shown = RunProgress("demo", run_dir, tensorboard=False)  # run.log; the sub-flows show their own progress
    (run_dir / "demo_config.json").write_text(json.dumps(config.to_dict(), indent=2))
    demo_run = flow_run.name or "demo"
    # Named sub-flow runs, so that the summary can say which runs to open in the UI.
    names = {"demo": demo_run, "sft": f"{demo_run}-sft", "adapt": f"{demo_run}-adapt"}
    stages: dict[str, float] = {}

    start = time.perf_counter()
    sft = sft_flow.with_options(flow_run_name=names["sft"])(config.sft_config())
    stages["sft_flow"] = time.perf_counter() - start  # demo collection (or the cache) + behaviour cloning
    stages["sft_training"] = sft["training"][0]["wall_time_s"]
    print(f"pre-trained the base on {len(config.pretrain_tasks)} task(s): {sft['checkpoints'][0]}")

    start = time.perf_counter()
    adapt = adapt_flow.with_options(flow_run_name=names["adapt"])(config.adapt_config(sft["checkpoints"][0]))
    stages["adapt_flow"] = time.perf_counter() - start  # evaluations, iterations, insertion
    for when in ("before", "after"):
        path = Path(adapt["run_dir"]) / f"eval_{when}.json"
        if path.is_file():
            stages[f"eval_{when}"] = json.loads(path.read_text())["wall_time_s"]

    stages["total"] = shown.clock.total()
    summary = build_summary(config, sft, adapt, stages, ui_pointers(current_ui_url(), names, str(flow_run.id)))
    publish_summary_task(summary, str(run_dir / "demo_result.json"))
    print(format_summary(summary))  # a log line for the UI and run.log; `agentic-vla demo` prints it too
    shown.finish(None)
    return summary
