"""The benchmark suite's framework: profiles, the run context, and cached building blocks.

Every protocol (``ops/bench/protocols/<name>.py``) is a Prefect flow ``bench-<name>`` that composes
three cached building blocks around the project's own flows:

* ``sft_base``: the ``sft`` flow, cached by a hash of its settings under ``runs/bench/_sft/<hash>``,
  so that protocols (and profiles) that need the same base policy train it once;
* ``adapt_arm``: the ``adapt`` flow for one (arm, task, seed), its result kept as JSON in the
  protocol's work folder; a finished arm is read back, an interrupted one resumes (the ``adapt``
  flow resumes from its newest checkpoint);
* ``evaluate_arm``: the ``evaluate`` flow, cached the same way.

``write_results`` writes ``results/<protocol>/<protocol>.json`` (+ ``.md`` and PNG plots) with the
command, versions, machine and wall time (``ops.bench.common.BenchmarkRecord``), the profile and
what it cut relative to the paper's settings, the embedded stand-ins used, and the paper's numbers
where the paper states them (``ops.bench.paper_numbers``).

Cost model: rollouts are the whole cost, at ``CALIBRATION_STEPS_PER_S`` env steps/s with 2 worker
processes on the native control step (results/rollout_throughput). Failing episodes run to the
step cap, so an upper bound of a protocol's cost is (episodes x step cap) / that rate;
``plan_hours`` computes it and the quick profile is sized so that each protocol's bound is at most
about three hours.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import shutil
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

from agentic_vla.config import is_int, non_negative_int, positive_int, positive_ints
from agentic_vla.errors import ConfigError

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "robosuite")
SUITE_LABELS = {"libero_spatial": "LIBERO-Spatial", "libero_object": "LIBERO-Object", "libero_goal": "LIBERO-Goal",
                "libero_10": "LIBERO-Long", "robosuite": "robosuite (extra)"}
PROTOCOLS = ("main", "oneshot", "cross_task", "efficiency", "ablation", "controls", "decomposition", "suggestions")
# Env steps/s of an adapt iteration with 2 workers on the native control step, rounded down from
# the measured rate (results/rollout_throughput); the robosuite step's calibration was 80.
CALIBRATION_STEPS_PER_S = 320.0

# The embedded defaults every protocol runs on; written into each results file.
BACKENDS = {
    "policy": "TinyVLA (embedded, not OpenVLA-OFT)",
    "decomposer": "rule decomposer",
    "progress_critic": "state progress critic (stand-in for VLAC)",
    "exploration_critic": "scene critic (stand-in for a VLM)",
}

# The JSON keys (inside "results") each protocol's README table reads. A path "rows[].x" means
# every element of the list "rows" has a key "x". The smoke tests check every one.
README_FIELDS: dict[str, list[str]] = {
    "main": ["rows", "rows[].suite", "rows[].arm", "rows[].success", "rows[].success.mean", "rows[].success.std",
             "rows[].tasks", "delta_vs_sft", "curriculum"],
    "oneshot": ["rows", "rows[].suite", "rows[].arm", "rows[].success", "rows[].success.mean",
                "rows[].success.std", "rows[].tasks", "delta_vs_sft", "curriculum", "demos_per_task"],
    "cross_task": ["rows", "rows[].arm", "rows[].success", "rows[].success.mean", "rows[].success.std",
                   "rows[].final_progress", "rows[].final_progress.mean", "rows[].final_progress.std",
                   "source_tasks", "target_tasks"],
    "efficiency": ["rows", "rows[].arm", "rows[].iterations_to_target", "rows[].rollouts_to_target",
                   "rows[].reached", "rows[].ratio_vs_binary", "target_success", "criterion", "budget_iterations"],
    "ablation": ["rows", "rows[].arm", "rows[].ars", "rows[].lge", "rows[].em", "rows[].success",
                 "rows[].success.mean", "rows[].success.std", "rows[].warm_starts", "tasks"],
    "controls": ["rows", "rows[].group", "rows[].arm", "rows[].success", "rows[].success.mean",
                 "rows[].success.std", "rows[].rollouts", "tasks", "memory_seeding"],
    # the same list as ops/bench/protocols/decomposition.py's README_FIELDS (its smoke test checks both)
    "decomposition": ["rows", "rows[].decomposer", "rows[].n_subgoals", "rows[].coverage", "rows[].coverage_ordered",
                      "rows[].precision", "rows[].exact_sequence", "rows[].success", "rows[].success.mean",
                      "rows[].success.std", "sft_success", "downstream_tasks", "instructions", "llm"],
    "suggestions": ["rows", "rows[].variant", "rows[].condition", "rows[].value", "rows[].value.mean",
                    "rows[].value.std", "metric", "tasks"],
}


# ---------------------------------------------------------------------- profiles
@dataclass(frozen=True)
class Profile:
    """How large a benchmark run is. ``cuts`` says, in sentences, what differs from ``paper``."""

    name: str  # "smoke" | "quick" | "paper"
    suites: tuple[str, ...] = SUITES  # the suites of the per-suite tables (main, oneshot)
    tasks_per_suite: int | None = None  # first N tasks with a scripted expert; None: all
    task_lists: dict[str, tuple[str, ...]] = field(default_factory=dict)  # explicit tasks per suite
    long_suite: str = "libero_10"  # where the LIBERO-Long protocols run (efficiency, ablation, controls)
    # cross_task: (SFT source tasks, adaptation target tasks); None: LIBERO-Long -> LIBERO-Object tasks
    cross_tasks: tuple[tuple[str, ...], tuple[str, ...]] | None = None
    # Not stated by the paper; this project's choice (demos come from sampled placements, so any
    # number can be collected from a working expert).
    demos_per_task: int = 30
    # Per-suite exceptions to demos_per_task: where a suite's base must start in the band adaptation
    # can show (docs/benchmarks.md), e.g. {"libero_object": 1}.
    demos_by_suite: dict[str, int] = field(default_factory=dict)
    # What each per-suite table's (main, oneshot) SFT base is cloned from: "suite", every task of the
    # suite with a scripted expert, as the paper fine-tunes on a whole suite; "adapted", only the tasks
    # this profile adapts and evaluates. The two agree where a profile runs every task.
    sft_scope: str = "suite"
    sft_steps: int = 5000  # TrainConfig's default, the recipe every base in results/bc_recipe was measured with
    iterations: int = 50
    batch_size: int = 32
    group_size: int = 8
    max_steps: int | None = None  # cap on the episode length; None: each task's own
    # The cap never cuts a task below this multiple of its scripted expert's mean successful episode
    # length (results/experts): a cap the expert itself cannot finish within makes every arm fail
    # (quick once capped libero_10/0, whose expert then needed ~311 steps, at 300). None: the cap as given.
    expert_step_margin: float | None = None
    eval_episodes: int = 50
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    # The adapted arms of the per-suite tables (main, oneshot) beside the SFT base; "full" is the method.
    suite_arms: tuple[str, ...] = ("binary", "full")
    workers: int | None = None  # environment worker processes; None: one per core; 0: in-process
    cuts: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.name not in ("smoke", "quick", "paper"):
            raise ConfigError(f"Profile.name must be smoke, quick or paper, got {self.name!r}")
        for suite in (*self.suites, self.long_suite, *self.task_lists, *self.demos_by_suite):
            if suite not in SUITES:
                raise ConfigError(f"Profile {self.name}: unknown suite {suite!r}; suites are {', '.join(SUITES)}")
        for suite, n in self.demos_by_suite.items():
            positive_int(n, f"Profile {self.name}: demos_by_suite[{suite!r}]", unit="demos per task")
        positive_ints(self, "demos_per_task", "sft_steps", "iterations", "batch_size", "group_size", "eval_episodes",
                      where=f"Profile {self.name}")
        if self.group_size < 2 or self.batch_size % self.group_size:
            raise ConfigError(f"Profile {self.name}: batch_size={self.batch_size} must be a multiple of "
                              f"group_size={self.group_size} >= 2 (whole GRPO groups)")
        if self.cross_tasks is not None and (len(self.cross_tasks) != 2 or not all(self.cross_tasks)
                                             or set(self.cross_tasks[0]) & set(self.cross_tasks[1])):
            raise ConfigError(f"Profile {self.name}: cross_tasks must be (source tasks, target tasks), both "
                              "non-empty and disjoint: transfer is to tasks without demos")
        if self.sft_scope not in ("suite", "adapted"):
            raise ConfigError(f"Profile {self.name}: sft_scope must be 'suite' (the base is cloned from every task of "
                              f"the suite) or 'adapted' (only from the tasks adapted), got {self.sft_scope!r}")
        if self.tasks_per_suite is not None:
            positive_int(self.tasks_per_suite, f"Profile {self.name}: tasks_per_suite", unit="or None: all tasks")
        if self.max_steps is not None:
            positive_int(self.max_steps, f"Profile {self.name}: max_steps", unit="or None: each task's own")
        if not self.seeds:
            raise ConfigError(f"Profile {self.name}: seeds is empty")
        if "full" not in self.suite_arms or not set(self.suite_arms) <= {"binary", "full"}:
            raise ConfigError(f"Profile {self.name}: suite_arms={self.suite_arms!r} must hold 'full' (the method) and "
                              "may add 'binary'")
        if self.workers is not None:
            non_negative_int(self.workers, f"Profile {self.name}: workers", zero="runs in-process, None one per core")

    # -- tasks
    def demos_for(self, suite: str) -> int:
        """SFT demos per task of ``suite``'s base (``demos_by_suite``, else ``demos_per_task``)."""
        return self.demos_by_suite.get(suite, self.demos_per_task)

    def tasks(self, suite: str) -> list[str]:
        """The tasks this profile runs on ``suite``: the explicit list, else the first
        ``tasks_per_suite`` tasks that have a scripted expert (a task without one has no demos)."""
        if suite in self.task_lists:
            return list(self.task_lists[suite])
        with_expert, _ = tasks_with_expert(suite)
        return with_expert if self.tasks_per_suite is None else with_expert[: self.tasks_per_suite]

    def sft_tasks(self, suite: str) -> list[str]:
        """The tasks ``suite``'s base is cloned from (``sft_scope``): every task of the suite with a
        scripted expert, then any adapted task outside that list; or only the adapted tasks."""
        adapted = self.tasks(suite)
        if self.sft_scope == "adapted":
            return adapted
        with_expert, _ = tasks_with_expert(suite)
        return with_expert + [t for t in adapted if t not in with_expert]

    def tasks_left_out(self) -> dict[str, str]:
        """{task: why} for the tasks of every suite this profile does not run for want of a
        working scripted expert (see ``tasks_with_expert``)."""
        out: dict[str, str] = {}
        for suite in SUITES:
            out.update(tasks_with_expert(suite)[1])
        return out

    def step_cap(self, task: str) -> int | None:
        """The ``max_steps`` override for ``task``: the cap where it shortens the task, else None."""
        from agentic_vla.envs import get_task

        own = get_task(task).max_steps
        if self.max_steps is None:
            return None
        cap = self.max_steps
        expert = measured_expert_steps().get(task) if self.expert_step_margin is not None else None
        if expert:
            cap = max(cap, math.ceil(self.expert_step_margin * expert))
        return cap if cap < own else None

    def episode_steps(self, task: str) -> int:
        """Upper bound of one episode's length (failing episodes run to the cap)."""
        from agentic_vla.envs import get_task

        return self.step_cap(task) or get_task(task).max_steps

    def resolved_workers(self) -> int:
        if self.workers is not None:
            return self.workers
        from agentic_vla.rollout import default_workers

        return default_workers()

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["task_lists"] = {k: list(v) for k, v in self.task_lists.items()}
        data["cross_tasks"] = None if self.cross_tasks is None else [list(t) for t in self.cross_tasks]
        return data


# Measured scripted-expert success (ops.bench.expert_success), read to leave out tasks whose
# expert cannot supply a profile's demos. Demos start from sampled placements, ATTEMPTS_PER_DEMO per
# demo asked for, and only successful episodes become demos: a task needs success x attempts >= 1
# demo with a margin, whatever the number of demos (LIBERO's 50 fixed states bound nothing here).
EXPERT_RESULTS = ("results/experts/expert_success.json", "results/experts/expert_success_long_goal.json")
EXPERT_MARGIN = 1.1


@functools.lru_cache(maxsize=None)
def _measured_expert(field: str) -> tuple[tuple[str, float], ...]:
    """``field`` of every task's row in the expert benchmarks (results/experts), where present.
    Read once per process: ``step_cap`` asks for every task of every arm and plan."""
    root = Path(__file__).resolve().parents[3]
    values: dict[str, float] = {}
    for name in EXPERT_RESULTS:
        data = _read_json(root / name)
        for task, row in ((data or {}).get("results") or {}).items():
            if isinstance(row, dict) and row.get(field) is not None:
                values[task] = float(row[field])
    return tuple(values.items())  # immutable: the cached value cannot be changed by a caller


def measured_expert_success() -> dict[str, float]:
    return dict(_measured_expert("success_rate"))


def measured_expert_steps() -> dict[str, float]:
    """Mean length of the scripted experts' successful episodes per task, where measured."""
    return dict(_measured_expert("mean_steps_successful"))


def tasks_with_expert(suite: str) -> tuple[list[str], dict[str, str]]:
    """(tasks of ``suite`` whose scripted expert can supply demos, {task left out: why}), in
    registry order: a task needs an expert whose measured success (results/experts) times the
    collector's ``ATTEMPTS_PER_DEMO`` is at least ``EXPERT_MARGIN``; an unmeasured expert counts."""
    from agentic_vla.envs import list_tasks
    from agentic_vla.experts import has_expert
    from tasks.collect import ATTEMPTS_PER_DEMO

    rates = measured_expert_success()
    have, lack = [], {}
    for spec in list_tasks(suite):
        rate = rates.get(spec.name)
        if not has_expert(spec):
            lack[spec.name] = "no scripted expert"
        elif rate is not None and rate == 0.0:
            lack[spec.name] = "its scripted expert never succeeded (results/experts)"
        elif rate is not None and rate * ATTEMPTS_PER_DEMO < EXPERT_MARGIN:
            lack[spec.name] = (f"its scripted expert succeeded on {rate:.0%} of the measured initial states, too few "
                               f"for a demo per {ATTEMPTS_PER_DEMO} placements tried with a margin")
        else:
            have.append(spec.name)
    return have, lack


_PAPER = Profile(name="paper")

# Greedy success of a base (50 held-out episodes) where adaptation can show: from 0.25 a group of 8
# rollouts holds both a success and a failure about 9 times in 10, so GRPO has contrasts to learn
# from; up to 0.70 there are 30 points or more to gain, which 50 evaluation episodes can resolve.
BASE_BAND = (0.25, 0.70)

# The recipe's operating point (the demo's: docs/recipe.md): 20 iterations of 4 groups of 8, a 240-step
# cap; one task per suite and one seed where a protocol compares many arms, to stay within ~3 h each.
# Each suite's demos: the fewest whose base reached BASE_BAND's floor (mean over seeds) on the BC curves
# (results/bc_recipe/bc_v4_curve_*.json, docs/benchmarks.md); Object and Spatial are above the band
# even with one demo. Those curves cloned single tasks, so Table 1's bases do too (sft_scope
# "adapted"); one-shot clones the whole suite, one demo per task, as the paper's Table 2 does.
_QUICK = Profile(
    name="quick", tasks_per_suite=1, demos_per_task=10,
    demos_by_suite={"libero_spatial": 1, "libero_object": 1, "libero_goal": 2, "libero_10": 10, "robosuite": 10},
    iterations=20, batch_size=32, group_size=8, max_steps=240, expert_step_margin=1.5, eval_episodes=50,
    seeds=(0,), workers=2, sft_scope="adapted",
)

# One task, one seed, one iteration, tiny episodes: checks that every protocol runs end to end and
# writes every field its README table reads, in CI (not a measurement). The LIBERO-Long protocols run
# on robosuite/lift here, and cross-task transfer on robosuite/stack -> robosuite/lift, because a
# LIBERO environment costs 2-4 s to build and 2 s per reset.
_SMOKE = Profile(
    name="smoke", suites=("robosuite",), tasks_per_suite=1, long_suite="robosuite",
    task_lists={"robosuite": ("robosuite/lift",)}, cross_tasks=(("robosuite/stack",), ("robosuite/lift",)),
    demos_per_task=1, sft_steps=50, iterations=1, batch_size=2, group_size=2, max_steps=12, eval_episodes=1,
    seeds=(0,), workers=0, sft_scope="adapted",
)

# Per-protocol adjustments of the quick profile, so that each protocol's cost bound stays within ~3 h
# on 2 cores (the protocols differ in how many arms they run; see each module's ``plan``).
QUICK_OVERRIDES: dict[str, dict] = {
    "main": {},
    # The paper's Table 2 is on the four LIBERO suites, where its one-shot claim is averaged; the claim
    # is full method vs SFT base, and binary GRPO on top would double a run that is already ~2 h.
    "oneshot": {"demos_per_task": 1, "demos_by_suite": {}, "suites": SUITES[:4], "suite_arms": ("full",),
                "sft_scope": "suite"},
    "cross_task": {},
    # Iterations to reach a target are the measurement: 3 seeds and the full 20 iterations (~3 h bound).
    "efficiency": {"seeds": (0, 1, 2)},
    "ablation": {},
    "controls": {"iterations": 12},
    "decomposition": {},
    "suggestions": {},
}
PAPER_OVERRIDES: dict[str, dict] = {"oneshot": {"demos_per_task": 1}}
SMOKE_OVERRIDES: dict[str, dict] = {}

PROFILES: dict[str, Profile] = {"smoke": _SMOKE, "quick": _QUICK, "paper": _PAPER}
_OVERRIDES = {"smoke": SMOKE_OVERRIDES, "quick": QUICK_OVERRIDES, "paper": PAPER_OVERRIDES}


def get_profile(name: str, seeds: int | None = None, protocol: str | None = None) -> Profile:
    """The named profile, with ``protocol``'s adjustments and ``seeds`` seeds (0..N-1) if given,
    its ``cuts`` written out against the paper profile."""
    if name not in PROFILES:
        raise ConfigError(f"unknown profile {name!r}; choose one of {', '.join(PROFILES)}")
    profile = PROFILES[name]
    changes = dict(_OVERRIDES[name].get(protocol, {})) if protocol else {}
    if seeds is not None:
        if not is_int(seeds) or seeds < 1:
            raise ConfigError(f"--seeds must be a positive number of seeds, got {seeds!r}")
        changes["seeds"] = tuple(range(seeds))
    profile = dataclasses.replace(profile, **changes) if changes else profile
    paper = dataclasses.replace(_PAPER, **(PAPER_OVERRIDES.get(protocol, {}) if protocol else {}))
    return dataclasses.replace(profile, cuts=describe_cuts(profile, paper))


def _cap_or_own(profile: Profile, task: str) -> int:
    """The episode length ``profile`` runs ``task`` at: its cap, or the task's own limit where the
    cap does not shorten it."""
    from agentic_vla.envs import get_task

    return profile.step_cap(task) or get_task(task).max_steps


def describe_cuts(profile: Profile, paper: Profile = _PAPER) -> list[str]:
    """Sentences saying what ``profile`` runs differently from ``paper`` (empty for paper itself)."""
    cuts = []
    if profile.suites != paper.suites:
        cuts.append(f"Per-suite tables cover {', '.join(profile.suites)} only (paper: {', '.join(paper.suites)}).")
    if profile.task_lists or profile.tasks_per_suite != paper.tasks_per_suite:
        lists = "; ".join(f"{s}: {', '.join(t)}" for s, t in profile.task_lists.items())
        per = "all" if profile.tasks_per_suite is None else f"the first {profile.tasks_per_suite}"
        cuts.append(f"Tasks: {per} task(s) with a scripted expert per suite"
                    + (f", and exactly these where named ({lists})" if lists else "") + " (paper: all tasks of a suite).")
    if profile.sft_scope != paper.sft_scope:
        scope = {"suite": "every task of the suite with a scripted expert", "adapted": "the adapted tasks only"}
        cuts.append(f"The per-suite tables' SFT bases are cloned from {scope[profile.sft_scope]} "
                    f"(paper: {scope[paper.sft_scope]}).")
    if profile.cross_tasks is not None:
        source, target = profile.cross_tasks
        cuts.append(f"Cross-task transfer runs SFT on {', '.join(source)} and adapts to {', '.join(target)} "
                    "(paper: LIBERO-Long -> LIBERO-Object).")
    if profile.long_suite != paper.long_suite:
        cuts.append(f"The LIBERO-Long protocols (efficiency, ablation, controls) run on {profile.long_suite} "
                    f"(paper: {paper.long_suite}).")
    for name, what in (("demos_per_task", "SFT demos per task"), ("sft_steps", "SFT steps"),
                       ("iterations", "GRPO iterations per adaptation"), ("batch_size", "rollouts per iteration"),
                       ("group_size", "rollouts per GRPO group"), ("eval_episodes", "evaluation episodes per task")):
        if getattr(profile, name) != getattr(paper, name):
            cuts.append(f"{what[0].upper() + what[1:]}: {getattr(profile, name)} (paper: {getattr(paper, name)}).")
        if name == "demos_per_task" and profile.demos_by_suite != paper.demos_by_suite:
            by = ", ".join(f"{s} {n}" for s, n in profile.demos_by_suite.items()) or "none"
            cuts.append(f"SFT demos per task where a suite differs: {by} (paper: {paper.demos_per_task} on every suite).")
    if profile.max_steps != paper.max_steps:
        floor = ("" if profile.expert_step_margin is None else
                 f", but never below {profile.expert_step_margin:g}x the task's scripted expert's mean successful "
                 f"episode length (results/experts; e.g. libero_10/0: {_cap_or_own(profile, 'libero_10/0')})")
        cuts.append(f"Episodes are capped at {profile.max_steps} steps where a task allows more{floor} "
                    "(paper: each task's own limit, e.g. 520 on LIBERO-Long).")
    if profile.suite_arms != paper.suite_arms:
        cuts.append(f"The per-suite tables run only {', '.join(profile.suite_arms)} beside the SFT base "
                    f"(paper: {', '.join(paper.suite_arms)}).")
    if len(profile.seeds) != len(paper.seeds):
        cuts.append(f"Seeds: {len(profile.seeds)} ({', '.join(map(str, profile.seeds))}) (paper: {len(paper.seeds)}).")
    return cuts


def plan_hours(env_steps: int, steps_per_s: float = CALIBRATION_STEPS_PER_S) -> float:
    """Upper bound of the wall time of ``env_steps`` environment steps at the calibrated rate."""
    return env_steps / steps_per_s / 3600.0


def adapt_episodes(profile: Profile, eval_before: bool = False) -> int:
    """Episodes one ``adapt_arm`` runs: training rollouts plus its evaluation(s)."""
    return profile.iterations * profile.batch_size + profile.eval_episodes * (2 if eval_before else 1)


# ---------------------------------------------------------------------- the run context
@dataclass
class BenchContext:
    """One protocol run: its profile, where it writes, and what it has recorded so far."""

    protocol: str
    profile: Profile
    out_dir: Path | None = None  # default results/<protocol>/
    work_dir: Path | None = None  # default runs/bench/<protocol>/<profile>/: checkpoints, per-arm JSON
    sft_cache: Path = Path("runs/bench/_sft")  # shared by every protocol and profile
    data_dir: Path = Path("data/demos")  # expert demos, reused across runs once collected
    command: str | None = None  # the command line to record (the CLI passes its own)
    record: object = None  # ops.bench.common.BenchmarkRecord, created here
    # Adaptation and evaluation runs this invocation ran vs read back from earlier ones: a resumed
    # protocol's wall time covers only what it ran, and the results say so.
    # adapt_wall_s: the adaptation runs' own wall time, summed whether run now or read back.
    runs: dict = field(default_factory=lambda: {"adapt_ran": 0, "adapt_reused": 0, "eval_ran": 0, "eval_reused": 0,
                                                "sft_ran": 0, "sft_reused": 0, "adapt_wall_s": 0.0})
    sft_seen: set = field(default_factory=set)  # SFT bases counted in ``runs`` (a protocol may ask twice)

    def __post_init__(self) -> None:
        from ops.bench.common import BenchmarkRecord

        if self.protocol not in PROTOCOLS:
            raise ConfigError(f"unknown protocol {self.protocol!r}; protocols are {', '.join(PROTOCOLS)}")
        self.out_dir = Path(self.out_dir) if self.out_dir is not None else Path("results") / self.protocol
        self.work_dir = (Path(self.work_dir) if self.work_dir is not None
                         else Path("runs/bench") / self.protocol / self.profile.name)
        self.sft_cache, self.data_dir = Path(self.sft_cache), Path(self.data_dir)
        if self.record is None:
            self.record = BenchmarkRecord(self.protocol, notes="embedded stand-ins: " + "; ".join(BACKENDS.values()))

    @property
    def seeds(self) -> tuple[int, ...]:
        return self.profile.seeds

    def memory_dir(self, arm: str, seed: int) -> Path:
        """The Experience Memory of one arm and seed (arms never share a memory)."""
        return self.work_dir / "memory" / f"{_safe(arm)}-seed{seed}"

    def arm_dir(self, arm: str, task: str, seed: int) -> Path:
        from agentic_vla.envs import get_task

        return self.work_dir / "arms" / _safe(arm) / get_task(task).slug / f"seed{seed}"


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def settings_hash(settings: dict) -> str:
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except json.JSONDecodeError:
        # A file cut short by a killed run: redo that step rather than fail the whole protocol.
        print(f"warning: {path} is not valid JSON (an interrupted write?); recomputing it")
        return None


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(data, indent=2, default=float))
    partial.replace(path)  # atomic: a cached result is either complete or absent


# ---------------------------------------------------------------------- building blocks
# The training position noise every cached base was trained with while TrainConfig's default was
# 3 mm: their settings hold no noise key, so a base at another default gets its own cache entry.
CACHED_BASES_POSITION_NOISE = 0.003


def sft_base_settings(tasks: Sequence[str], demos_per_task: int, sft_steps: int, seed: int,
                      train: dict | None = None, perturbation: dict | None = None, dagger: dict | None = None) -> dict:
    """What identifies a base in the SFT cache (``sft_base``): everything its training reads."""
    from agentic_vla.experts import EXPERT_VERSION
    from agentic_vla.policy.training import TrainConfig

    settings = {"tasks": sorted(tasks), "demos_per_task": demos_per_task, "sft_steps": sft_steps,
                "seed": seed, "obs_mode": "lowdim", "policy": {}, "expert_version": EXPERT_VERSION,
                "demo_states": "sampled"}  # tasks.collect.INIT_STATES: demos from placements no evaluation uses
    if dagger is not None:
        settings["dagger"] = dict(sorted(dagger.items()))
    if train:
        settings["train"] = dict(sorted(train.items()))
    if perturbation is not None:  # absent from plain bases' settings, so their cached checkpoints stay valid
        settings["perturbation"] = dict(sorted(perturbation.items()))
    noise = TrainConfig.position_noise
    if "position_noise" not in (train or {}) and noise != CACHED_BASES_POSITION_NOISE:
        settings["position_noise"] = noise
    return settings


def sft_base(ctx: BenchContext, tasks: Sequence[str], demos_per_task: int, seed: int,
             train: dict | None = None, perturbation: dict | None = None, dagger: dict | None = None) -> str:
    """A base policy trained by the ``sft`` flow on ``tasks``; cached by its settings, so every
    protocol asking for the same base (same tasks, demos, steps, seed) reuses one checkpoint.
    ``train``: further ``TrainConfig`` fields (e.g. ``suggestion_fraction``); ``perturbation``:
    ``PerturbationConfig`` fields for perturbed demos with counterfactual branches (docs/lge.md);
    ``dagger``: ``DAggerConfig`` fields (expert-labelled rounds of the policy's own episodes)."""
    from flows.config import SFTRunConfig
    from flows.sft import sft_flow
    from agentic_vla.policy.training import TrainConfig

    settings = sft_base_settings(tasks, demos_per_task, ctx.profile.sft_steps, seed, train, perturbation, dagger)
    run_dir = ctx.sft_cache / settings_hash(settings)
    checkpoint = run_dir / "checkpoints" / f"seed{seed}"
    cached = _read_json(run_dir / "bench_sft.json") == settings and (checkpoint / "config.json").is_file()
    if str(checkpoint) not in ctx.sft_seen:  # each base counted once, however often a protocol asks for it
        ctx.sft_seen.add(str(checkpoint))
        ctx.runs["sft_reused" if cached else "sft_ran"] += 1
    if cached:
        return str(checkpoint)
    workers = ctx.profile.resolved_workers()
    config = SFTRunConfig(tasks=list(tasks), demos_per_task=demos_per_task, seeds=[seed], run_dir=str(run_dir),
                          data_dir=str(ctx.data_dir), train=TrainConfig(steps=ctx.profile.sft_steps, seed=seed, **(train or {})),
                          collect_workers=max(1, workers), perturbation=perturbation, dagger=dagger)
    sft_flow(config)
    _write_json(run_dir / "bench_sft.json", settings)  # written last: the cache entry is complete
    return str(checkpoint)


# Where and how rollouts run, not what is measured: a cached arm stays valid on another machine.
_NOT_IN_HASH = ("workers", "rollout_backend", "dask_address")


SUGGESTION_BASE_NOTE = ("every row starts from the suggestion recipe's SFT base (`agentic-vla sft --suggestions`: "
                        "perturbed demos with counterfactual branch points, half of the samples relabelled with "
                        "their hindsight suggestion; docs/lge.md), so that LGE rows can explore")


def suggestion_base(ctx: BenchContext, tasks: Sequence[str], demos_per_task: int, seed: int) -> str:
    """``sft_base`` with the settings of ``agentic-vla sft --suggestions``: a base that follows
    suggestions, which protocols with LGE rows need (the adapt flow turns LGE off otherwise)."""
    from flows.config import SUGGESTION_BRANCHES, SUGGESTION_FRACTION

    return sft_base(ctx, tasks, demos_per_task, seed, train={"suggestion_fraction": SUGGESTION_FRACTION},
                    perturbation={"branches": SUGGESTION_BRANCHES})


def _result_settings(config: dict) -> dict:
    return {k: v for k, v in config.items() if k not in _NOT_IN_HASH}


def _adapt_config(ctx: BenchContext, arm: str, task: str, base: str, seed: int, overrides: dict):
    """The arm's AdaptRunConfig: the profile's settings, the arm's overrides over them (a nested
    config's mapping merges key by key), read by the one dict -> config path."""
    from agentic_vla.config import check_keys, from_dict, merge_overrides
    from flows.adapt_config import AdaptRunConfig

    profile = ctx.profile
    check_keys(overrides, [f.name for f in dataclasses.fields(AdaptRunConfig)], f"arm {arm!r}")
    overrides = dict(overrides)
    if isinstance(overrides.get("reward"), str):  # shorthand: reward="binary"
        overrides["reward"] = {"kind": overrides["reward"]}
    settings = {"task": task, "base_checkpoint": base, "run_dir": str(ctx.arm_dir(arm, task, seed)),
                "memory": str(ctx.memory_dir(arm, seed)), "iterations": profile.iterations,
                "grpo": {"group_size": profile.group_size, "batch_size": profile.batch_size},
                "eval_episodes": profile.eval_episodes, "eval_before": False,
                # LIBERO groups start from sampled placements, never one of the 50 evaluation states.
                "train_states": "sampled",
                "workers": profile.resolved_workers(), "max_steps": profile.step_cap(task), "seed": seed}
    return from_dict(AdaptRunConfig, merge_overrides(settings, overrides), f"arm {arm!r}")


def adapt_arm(ctx: BenchContext, arm: str, task: str, base: str, seed: int, **adapt_overrides) -> dict:
    """One adaptation run (the ``adapt`` flow) of ``arm`` on ``task`` from ``base``.

    The profile gives iterations, batch, group, evaluation episodes, step cap and workers;
    ``adapt_overrides`` are ``AdaptRunConfig`` fields (``reward="binary"`` is short for
    ``RewardConfig(kind="binary")``, ``grpo={...}`` updates the profile's GRPO settings). The
    starting policy is not evaluated (``eval_before=False``): protocols evaluate the base once with
    ``evaluate_arm``. Returns the flow's ``adapt_result`` plus ``arm``, ``seed``, ``metrics`` (one
    row per iteration), ``rollouts`` and ``wall_time_s``; a finished arm with the same settings is
    read back from ``bench_arm.json`` instead of run again.
    """
    config = _adapt_config(ctx, arm, task, base, seed, adapt_overrides)
    run_dir = Path(config.run_dir)
    key = settings_hash(_result_settings(config.to_dict()))
    cached = _read_json(run_dir / "bench_arm.json")
    if cached is not None and cached.get("settings_hash") == key:
        if isinstance(cached.get("lge"), bool):  # written before "lge" kept what the flow did: ask its result
            cached["lge_requested"] = cached["lge"]
            cached["lge"] = (_read_json(run_dir / "adapt_result.json") or {}).get("lge", "not recorded")
        ctx.runs["adapt_reused"] += 1
        ctx.runs["adapt_wall_s"] += cached.get("wall_time_s", 0.0)
        return cached
    ctx.runs["adapt_ran"] += 1
    if cached is not None:
        # Settings changed (e.g. another profile size): the old checkpoints must not be resumed.
        print(f"{run_dir}: settings changed since the cached run; starting it afresh")
        shutil.rmtree(run_dir)
    from flows.adapt import adapt_flow

    start = time.perf_counter()
    result = dict(adapt_flow(config))
    metrics = _read_json(run_dir / "metrics.json") or []
    result.update({"arm": arm, "seed": seed, "settings_hash": key, "metrics": metrics,
                   "rollouts": config.iterations * config.grpo.batch_size,
                   "reward_kind": config.reward.kind, "lge_requested": config.explorer is not None,
                   "lge": result.get("lge", "not recorded"),  # what the flow did: "on", or "off: <why>"
                   "em": config.use_memory, "retrieval_mode": config.retrieval,
                   "memory_dir": config.memory, "wall_time_s": round(time.perf_counter() - start, 2)})
    _write_json(run_dir / "bench_arm.json", result)
    ctx.runs["adapt_wall_s"] += result["wall_time_s"]
    return result


def evaluate_arm(ctx: BenchContext, arm: str, checkpoint: str, tasks: Sequence[str], seed: int) -> dict:
    """Success of ``checkpoint`` on each task (the ``evaluate`` flow, one run per task so that
    each gets its own step cap, the same as ``adapt_arm`` uses). Returns
    ``{"arm", "seed", "checkpoint", "tasks": {task: success_rate}, "mean"}``, cached."""
    from agentic_vla.envs import get_task
    from flows.config import EvalRunConfig
    from flows.evaluate import evaluate_flow

    out = {"arm": arm, "seed": seed, "checkpoint": checkpoint, "tasks": {}}
    for task in tasks:
        run_dir = ctx.work_dir / "eval" / _safe(arm) / get_task(task).slug / f"seed{seed}"
        config = EvalRunConfig(checkpoints=[checkpoint], tasks=[task], episodes=ctx.profile.eval_episodes,
                               run_dir=str(run_dir), workers=ctx.profile.resolved_workers(),
                               max_steps=ctx.profile.step_cap(task))
        key = settings_hash(_result_settings(config.to_dict()) | {"seed": seed})
        cached = _read_json(run_dir / "bench_eval.json")
        ran = cached is None or cached.get("settings_hash") != key
        ctx.runs["eval_ran" if ran else "eval_reused"] += 1
        if ran:
            result = evaluate_flow(config)
            cached = {"settings_hash": key, "success_rate": result["summary"][0]["success_rate_mean"]}
            _write_json(run_dir / "bench_eval.json", cached)
        out["tasks"][task] = cached["success_rate"]
    out["mean"] = statistics.fmean(out["tasks"].values()) if out["tasks"] else None
    return out


def summarise(values: Iterable[float | None]) -> dict:
    """Mean and population std over seeds (the convention of ``tasks.evaluate.summarize_over_seeds``);
    None entries (e.g. a run that never reached a target) are left out of the mean and counted."""
    values = list(values)
    present = [float(v) for v in values if v is not None]
    return {"mean": statistics.fmean(present) if present else None,
            "std": statistics.pstdev(present) if len(present) > 1 else (0.0 if present else None),
            "n": len(present), "values": values}


def fmt(summary: dict | None, scale: float = 100.0, digits: int = 1) -> str:
    """``mean +- std`` of a ``summarise`` dict for a Markdown table (success rates in percent)."""
    if not summary or summary.get("mean") is None:
        return "n/a"
    return f"{summary['mean'] * scale:.{digits}f} ± {summary['std'] * scale:.{digits}f}"


def success_counts(summary: dict | None, episodes: int | None, per_task: dict | None = None,
                   n_tasks: int = 1) -> tuple[int, int] | None:
    """(successes, episodes) pooled over tasks and seeds; None without the evaluation size or a rate.

    ``per_task`` maps a task to its ``summarise`` dict of per-seed rates, each over ``episodes``
    episodes; without it, ``summary``'s per-seed values are means over ``n_tasks`` tasks."""
    if not episodes:
        return None
    if per_task:
        rates = [v for t in per_task.values() for v in t.get("success", t)["values"] if v is not None]
        size = episodes
    else:
        rates = [v for v in (summary or {}).get("values", []) if v is not None]
        size = episodes * n_tasks
    if not rates:
        return None
    return sum(round(r * size) for r in rates), size * len(rates)


def fmt_rate(summary: dict | None, episodes: int | None, per_task: dict | None = None, n_tasks: int = 1) -> str:
    """A success-rate cell in percent: the rate pooled over tasks and seeds with its 95% Wilson
    interval, ``"34.0 [22.4, 47.6]"``, and ``± std`` over seeds where there are several; without the
    evaluation size (files that did not record it), ``fmt``'s ``mean ± std``."""
    from agentic_vla.stats import wilson_interval

    counts = success_counts(summary, episodes, per_task, n_tasks)
    if counts is None:
        return fmt(summary)
    k, n = counts
    low, high = wilson_interval(k, n)
    seeds = len([v for v in summary["values"] if v is not None])
    spread = f" ± {100 * summary['std']:.1f}" if seeds > 1 else ""
    return f"{100 * k / n:.1f}{spread} [{100 * low:.1f}, {100 * high:.1f}]"


RATE_CAPTION = ("percent, pooled over the evaluation episodes of every task and seed, with its 95% Wilson "
                "interval in brackets (± the std over seeds where there are several)")


# ---------------------------------------------------------------------- results
def missing_readme_fields(protocol: str, data: dict) -> list[str]:
    """The README_FIELDS paths of ``protocol`` absent from ``data["results"]``."""
    missing = []
    for path in README_FIELDS[protocol]:
        if not _has_path(data.get("results", {}), path.split(".")):
            missing.append(path)
    return missing


def _has_path(node, parts: list[str]) -> bool:
    if not parts:
        return True
    head, rest = parts[0], parts[1:]
    if head.endswith("[]"):
        items = node.get(head[:-2]) if isinstance(node, dict) else None
        return isinstance(items, list) and bool(items) and all(_has_path(i, rest) for i in items)
    return isinstance(node, dict) and head in node and _has_path(node[head], rest)


def resumed_note(runs: dict) -> str:
    """'' for a run that ran everything, else what it read back from earlier invocations."""
    kinds = (("adapt", "adaptation runs"), ("eval", "evaluations"), ("sft", "SFT bases"))
    reused = [f"{runs[k + '_reused']} of {runs.get(k + '_ran', 0) + runs[k + '_reused']} {what}"
              for k, what in kinds if runs.get(k + "_reused")]
    if not reused:
        return ""
    note = "resumed: " + ", ".join(reused) + " read back from earlier invocations, whose time the wall time leaves out"
    if runs.get("adapt_ran", 0) + runs.get("adapt_reused", 0):
        note += f"; the adaptation runs took {runs['adapt_wall_s']:.0f} s in all"
    return note


def write_results(ctx: BenchContext, payload: dict, markdown: str, plots: dict[str, Path] | None = None) -> Path:
    """Write ``<out_dir>/<protocol>.json`` (+ ``.md`` and PNGs) with provenance, profile, cuts,
    backends and the paper's numbers; returns the JSON path. Plots are copied into ``out_dir``."""
    from ops.bench.paper_numbers import paper_numbers

    out_dir = Path(ctx.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plot_files = {}
    for name, path in (plots or {}).items():
        path = Path(path)
        target = out_dir / f"{ctx.protocol}_{name}.png"
        if path.resolve() != target.resolve():
            shutil.copyfile(path, target)
        plot_files[name] = target.name
    ctx.record.results = payload
    ctx.record.settings = {"profile": ctx.profile.name, "seeds": list(ctx.seeds), "work_dir": str(ctx.work_dir)}
    data = ctx.record.to_dict()
    if ctx.command:
        data["command"] = ctx.command
    left_out = ctx.profile.tasks_left_out()
    data.update({"protocol": ctx.protocol, "profile": ctx.profile.to_dict(), "cuts": list(ctx.profile.cuts),
                 "tasks_without_working_expert": left_out,
                 "backends": dict(BACKENDS), "paper": paper_numbers(ctx.protocol), "plots": plot_files,
                 "runs": dict(ctx.runs), "resumed": resumed_note(ctx.runs)})
    path = out_dir / f"{ctx.protocol}.json"
    _write_json(path, data)
    path.with_suffix(".md").write_text(results_markdown(data, markdown))
    return path


def results_markdown(data: dict, body: str) -> str:
    """The ``.md`` of a results file: provenance header, the protocol's table ``body``, then the
    profile's cuts and the stand-ins, all read from the file's JSON ``data``."""
    resumed = f" ({data['resumed']})" if data.get("resumed") else ""
    header = (f"<!-- generated by `{data['command']}` on {data['started_utc']}, "
              f"wall time {data['wall_time_s']} s{resumed}; do not edit -->\n")
    profile = data["profile"]["name"]
    cuts = ("\n\nProfile `" + profile + "`; cut from the paper's settings: " + " ".join(data["cuts"])
            if data["cuts"] else f"\n\nProfile `{profile}` (the paper's settings).")
    backends = " Embedded stand-ins: " + "; ".join(data["backends"].values()) + "."
    left_out = data.get("tasks_without_working_expert") or {}
    if left_out:
        backends += (" Tasks left out for want of a working scripted expert: "
                     + "; ".join(f"{t} ({why})" for t, why in left_out.items()) + ".")
    return header + body.rstrip() + cuts + backends + "\n"


def rerender_markdown(json_path: Path, markdown: Callable[[dict], str]) -> Path:
    """Rewrite the ``.md`` next to a results JSON from that JSON alone, with the protocol's current
    ``markdown``: for a change of presentation, without measuring anything again."""
    json_path = Path(json_path)
    if not json_path.exists():
        raise ConfigError(f"{json_path} does not exist: run the protocol first")
    try:
        data = json.loads(json_path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{json_path} is not valid JSON ({exc}); run the protocol again") from None
    if not isinstance(data, dict) or not {"results", "profile", "cuts", "backends", "command"} <= set(data):
        raise ConfigError(f"{json_path} is not a benchmark results file (written by agentic-vla bench)")
    md = json_path.with_suffix(".md")
    results = dict(data["results"])  # files from before a protocol recorded its evaluation size
    results.setdefault("eval_episodes_per_task", data["profile"].get("eval_episodes"))
    md.write_text(results_markdown(data, markdown(results)))
    return md


# ---------------------------------------------------------------------- arms and plots shared by protocols
# AdaptRunConfig overrides of the arms several tables share. The explorer default is the scene
# critic (LGE on); the memory default is on (EM), with similarity retrieval.
ARMS: dict[str, dict] = {
    "binary": {"reward": "binary", "explorer": None, "use_memory": False},  # SimpleVLA-RL: no LGE, no EM
    "progress": {"reward": "progress", "explorer": None, "use_memory": False},  # dense progress, no weights
    "full": {"reward": "ars"},  # ARS + LGE + EM: the method
}


def lge_ran(result: dict) -> bool:
    """Whether an adapt result explored with LGE (the flow turns it off for a base not trained to
    follow suggestions, and says why)."""
    return isinstance(result.get("lge"), str) and result["lge"].startswith("on")


def tally_lge(tally: list[int], reasons: set[str], result: dict) -> None:
    """Count one full-method run in ``tally`` ([runs with LGE on, runs]); why LGE was off into ``reasons``."""
    ran = lge_ran(result)
    tally[0] += int(ran)
    tally[1] += 1
    if not ran:
        reasons.add(str(result.get("lge")))


def lge_counts(results: Sequence[dict]) -> dict:
    """{"on": runs that explored with LGE, "runs": all, "off_reasons": why it was off, sorted}."""
    tally, reasons = [0, 0], set()
    for result in results:
        tally_lge(tally, reasons, result)
    return {"on": tally[0], "runs": tally[1], "off_reasons": sorted(reasons)}


def lge_sentence(counts: str, reasons: Sequence[str] | None, subject: str = "Full-method runs") -> str:
    """The tables' line on LGE: ``counts`` ('0/1', or 'LIBERO-Spatial 0/1; ...') and why it was off."""
    why = "; ".join(reasons or [])
    return f"{subject} that explored with LGE: {counts}" + (f" (the others: LGE {why})." if why else ".")


def warm_started(result: dict) -> bool:
    """Whether an adapt result started from a mixture of memory entries (not a cold start)."""
    retrieval = result.get("retrieval")
    return isinstance(retrieval, dict) and retrieval.get("cold_start_reason") is None


def bar_plot(groups: Sequence[str], series: dict[str, Sequence[dict]], path: Path, ylabel: str,
             scale: float = 100.0, title: str = "") -> Path:
    """Grouped bars of ``summarise`` dicts (mean, std error bars): one group per entry of
    ``groups``, one bar per series."""
    from agentic_vla.plots import saved_figure
    import numpy as np

    x = np.arange(len(groups))
    width = 0.8 / max(1, len(series))
    with saved_figure(path, figsize=(max(5.0, 1.4 * len(groups) * max(1, len(series)) / 2), 3.4)) as (fig, ax):
        for i, (name, values) in enumerate(series.items()):
            means = [scale * (v["mean"] or 0.0) if v else 0.0 for v in values]
            stds = [scale * (v["std"] or 0.0) if v else 0.0 for v in values]
            ax.bar(x + (i - (len(series) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=name)
        if len(groups) > 4:  # long labels overlap when centred; anchor them at their bar instead
            ax.set_xticks(x, groups, rotation=30, ha="right", rotation_mode="anchor")
        else:
            ax.set_xticks(x, groups)
        ax.set_ylabel(ylabel)
        if title:
            ax.set_title(title)
        ax.legend(fontsize=8)
    return path
