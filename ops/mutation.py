"""Mutation spot check of the core formulas: does the fast test lane notice a plausible one-line bug?

Run by hand (not in CI; it takes minutes):

    .venv/bin/python -m ops.mutation                 # every mutant, report to results/mutation/
    .venv/bin/python -m ops.mutation --only A1 U1    # a few, report to stdout only
    .venv/bin/python -m ops.mutation --only A1 --tests tests/rl/test_bandit_learning.py --all-failures

The repository's committed tree (``git archive HEAD``; ``--worktree`` takes the working tree
instead) is unpacked into a temporary folder, never the checkout, which others edit meanwhile.
Each mutant replaces one exact fragment of one line there; ``TEST_FILES`` then run against it in
one pytest process (``-x``: the first failing test is the one reported) with a per-mutant timeout,
and the file is restored. A mutant is *killed* when pytest fails or times out, *survived* when
every test passes. A survivor must be explained in ``SURVIVORS`` (an equivalent mutant) or killed
by a new test; the script exits 1 while one is unexplained, and 2 when a mutant no longer applies
(its fragment changed in the source: update the list).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results" / "mutation"


@dataclass(frozen=True)
class Mutant:
    id: str
    file: str
    original: str  # an exact fragment that occurs once in the file
    mutated: str
    what: str


MUTANTS = [
    # --- group-relative advantages and the success-rate filter (agentic_vla/rl/advantages.py)
    Mutant("A1", "agentic_vla/rl/advantages.py", "(r - r.mean()) / (std + eps)", "(r.mean() - r) / (std + eps)",
           "advantage sign reversed"),
    Mutant("A2", "agentic_vla/rl/advantages.py", "(r - r.mean()) / (std + eps)", "r / (std + eps)",
           "advantage without the group-mean baseline"),
    Mutant("A3", "agentic_vla/rl/advantages.py", "r.std(ddof=1)", "r.std(ddof=0)", "biased std (ddof 0)"),
    Mutant("A4", "agentic_vla/rl/advantages.py", "not low <= rate <= high", "not low < rate < high",
           "filter exclusive at both bounds"),
    Mutant("A5", "agentic_vla/rl/advantages.py", "not low <= rate <= high", "not low < rate <= high",
           "filter exclusive at 0.1"),
    Mutant("A6", "agentic_vla/rl/advantages.py", "not low <= rate <= high", "not low <= rate < high",
           "filter exclusive at 0.9"),
    Mutant("A7", "agentic_vla/rl/advantages.py", "not low <= rate <= high", "low <= rate <= high",
           "filter inverted (keeps the groups outside the bounds)"),
    Mutant("A8", "agentic_vla/rl/advantages.py", "elif std < min_std:", "elif False:",
           "zero-variance groups no longer dropped"),
    # --- the clipped objective (agentic_vla/rl/grpo_loss.py)
    Mutant("L1", "agentic_vla/rl/grpo_loss.py", "ratio = logratio.exp()", "ratio = (-logratio).exp()",
           "ratio inverted: pi_old / pi_theta"),
    Mutant("L2", "agentic_vla/rl/grpo_loss.py", "logratio = log_probs - old_log_probs",
           "logratio = old_log_probs - log_probs", "log-ratio reversed (ratio and approx_kl)"),
    Mutant("L3", "agentic_vla/rl/grpo_loss.py", "pg_loss1 = -adv * ratio", "pg_loss1 = adv * ratio",
           "sign of the unclipped surrogate"),
    Mutant("L4", "agentic_vla/rl/grpo_loss.py", "policy_loss = masked_mean(", "policy_loss = -masked_mean(",
           "objective maximised instead of minimised"),
    Mutant("L5", "agentic_vla/rl/grpo_loss.py", "torch.max(pg_loss1, pg_loss2)", "torch.min(pg_loss1, pg_loss2)",
           "min instead of max of the clipped objective"),
    Mutant("L6", "agentic_vla/rl/grpo_loss.py", "torch.clamp(ratio, 1.0 - clip_low, 1.0 + clip_high)",
           "torch.clamp(ratio, 1.0 - clip_high, 1.0 + clip_low)", "clip bounds swapped"),
    Mutant("L7", "agentic_vla/rl/grpo_loss.py", "torch.clamp(ratio, 1.0 - clip_low, 1.0 + clip_high)",
           "torch.clamp(ratio, 1.0 - clip_low, 1.0 + clip_low)", "symmetric clip (upper bound 1 + clip_low)"),
    Mutant("L8", "agentic_vla/rl/grpo_loss.py", "log_ref_ratio.exp() - log_ref_ratio - 1.0",
           "log_ref_ratio.exp() + log_ref_ratio - 1.0", "k3 KL estimator sign"),
    Mutant("L9", "agentic_vla/rl/grpo_loss.py", "loss = loss + self.kl_coef * kl_ref",
           "loss = loss - self.kl_coef * kl_ref", "KL penalty rewarded instead of penalised"),
    Mutant("L10", "agentic_vla/rl/grpo_loss.py", "return (values * mask).sum() / mask.sum().clamp_min(1.0)",
           "return values.mean()", "token mean ignores the executed-action mask"),
    # --- the update loop (agentic_vla/rl/update.py)
    Mutant("U1", "agentic_vla/rl/update.py", "mb.old_log_probs, mb.advantages, mb.mask",
           "mb.old_log_probs, -mb.advantages, mb.mask",
           "advantages negated where the update hands them to the loss (issue #22)"),
    Mutant("U2", "agentic_vla/rl/update.py", "loss_fn(log_probs, mb.old_log_probs,", "loss_fn(mb.old_log_probs, log_probs,",
           "new and old log-probs swapped in the loss call"),
    Mutant("U3", "agentic_vla/rl/update.py", "torch.tensor([a for _, _, a in rows]",
           "torch.tensor([-a for _, _, a in rows]", "advantage sign flipped when the batch is built"),
    Mutant("U4", "agentic_vla/rl/update.py", ".unsqueeze(0) < executed.unsqueeze(1)",
           ".unsqueeze(0) <= executed.unsqueeze(1)", "one unexecuted chunk position credited"),
    Mutant("U5", "agentic_vla/rl/update.py", "enumerate(episodes) if keep[i]", "enumerate(episodes) if True",
           "dropped groups' decisions enter the batch"),
    Mutant("U6", "agentic_vla/rl/update.py", "success_bounds: tuple[float, float] = (0.1, 0.9)",
           "success_bounds: tuple[float, float] = (0.1, 0.8)", "default filter bound 0.9 -> 0.8"),
    Mutant("U7", "agentic_vla/rl/update.py", "policy.log_prob(mb.inputs, mb.tokens, config.temperature)",
           "policy.log_prob(mb.inputs, mb.tokens)", "log-probs recomputed at temperature 1, not the rollout's"),
    # --- the recipe's advantage std floor (agentic_vla/rl/advantages.py, GRPOConfig.adv_std_floor)
    Mutant("F1", "agentic_vla/rl/advantages.py", "std = max(std, std_floor)", "std = min(std, std_floor)",
           "std floor as a ceiling (min instead of max)"),
    Mutant("F2", "agentic_vla/rl/advantages.py", "std = max(std, std_floor)", "std = std",
           "std floor ignored"),
    Mutant("F3", "agentic_vla/rl/update.py", "std_floor=config.adv_std_floor)", "std_floor=0.0)",
           "the update does not pass the configured floor"),
    Mutant("F4", "agentic_vla/rl/update.py", "adv_std_floor: float = 0.1", "adv_std_floor: float = 0.0",
           "default floor 0.1 -> 0 (plain GRPO)"),
    # --- episode-weighted loss aggregation (GRPOConfig.loss_aggregation="episode")
    Mutant("G1", "agentic_vla/rl/grpo_loss.py", "return (1.0 / totals.clamp_min(1.0))[episode_ids].float()",
           "return torch.ones_like(totals)[episode_ids].float()", "episode weights all 1 (the token mean)"),
    Mutant("G2", "agentic_vla/rl/grpo_loss.py", "w = mask.to(values.dtype) * weights.to(values.dtype)",
           "w = mask.to(values.dtype)", "the weighted mean ignores the weights"),
    Mutant("G3", "agentic_vla/rl/grpo_loss.py", "self.clip_low, self.clip_high), mask, weights)",
           "self.clip_low, self.clip_high), mask)", "policy loss without the token weights"),
    Mutant("G4", "agentic_vla/rl/update.py", 'if config.loss_aggregation == "episode":',
           'if config.loss_aggregation == "token":', "aggregation modes swapped in the update"),
    Mutant("G5", "agentic_vla/rl/update.py", 'loss_aggregation: str = "episode"', 'loss_aggregation: str = "token"',
           "default aggregation episode -> token"),
    # --- the target-KL early stop (agentic_vla/rl/schedule.py, GRPOConfig.target_kl)
    Mutant("K1", "agentic_vla/rl/schedule.py", "approx_kl > target_kl", "approx_kl < target_kl",
           "stop when the KL is below the target"),
    Mutant("K2", "agentic_vla/rl/update.py", "                stopped = True\n                break\n",
           "                stopped = True\n", "the stop is flagged but the epoch goes on"),
    Mutant("K3", "agentic_vla/rl/update.py", "        if stopped:\n            break\n", "",
           "the stop ends the epoch only, the next epoch still runs"),
    Mutant("K4", "agentic_vla/rl/update.py", "target_kl: float | None = 0.02", "target_kl: float | None = None",
           "default target_kl 0.02 -> None"),
    # --- near-equal minibatches (agentic_vla/rl/schedule.py)
    Mutant("M1", "agentic_vla/rl/schedule.py",
           "return torch.tensor_split(order, max(1, math.ceil(len(order) / minibatch_size)))",
           "return torch.split(order, minibatch_size)", "full minibatches and a small remainder"),
    Mutant("M2", "agentic_vla/rl/schedule.py", "max(1, math.ceil(len(order) / minibatch_size))",
           "max(1, len(order) // minibatch_size)", "floor instead of ceil: fewer, larger minibatches"),
    # --- ARS rewards and capabilities (agentic_vla/rl/capability.py, agentic_vla/rl/rewards.py)
    Mutant("R1", "agentic_vla/rl/capability.py", "return 1.0 - np.asarray(capabilities, dtype=np.float64)",
           "return np.asarray(capabilities, dtype=np.float64)", "w_k = c_k"),
    Mutant("R2", "agentic_vla/rl/capability.py",
           "alpha * np.asarray(capabilities, dtype=np.float64) + (1.0 - alpha) * np.asarray(rates, dtype=np.float64)",
           "(1.0 - alpha) * np.asarray(capabilities, dtype=np.float64) + alpha * np.asarray(rates, dtype=np.float64)",
           "EMA coefficients swapped"),
    Mutant("R3", "agentic_vla/rl/rewards.py", "alpha: float = 0.9  # capability", "alpha: float = 0.5  # capability",
           "default EMA alpha 0.9 -> 0.5"),
    Mutant("R4", "agentic_vla/rl/rewards.py", "return values.max(axis=0) - values[0]",
           "return values[0] - values.max(axis=0)", "progress gain sign"),
    Mutant("R5", "agentic_vla/rl/rewards.py", "return values.max(axis=0) - values[0]", "return values[-1] - values[0]",
           "progress gain from the last check instead of the peak"),
    Mutant("R6", "agentic_vla/rl/rewards.py", "return float(weights @ deltas)", "return float(deltas.sum())",
           "ARS reward ignores the weights"),
    Mutant("R7", "agentic_vla/rl/rewards.py", "(values[at_milestone] >= config.success_threshold)",
           "(values[at_milestone] > config.success_threshold)", "achievement threshold exclusive"),
    Mutant("R8", "agentic_vla/rl/rewards.py", "            return tracker.weights\n",
           "            return uniform_weights(n_subgoals)\n", "ars kind uses uniform weights"),
    # --- the success term of the dense rewards (RewardConfig.success_coef)
    Mutant("S1", "agentic_vla/rl/rewards.py", "return coef * np.asarray(successes, dtype=np.float64) + ",
           "return 0.0 * np.asarray(successes, dtype=np.float64) + ", "success term dropped"),
    Mutant("S2", "agentic_vla/rl/rewards.py", "with_success_term(dense, successes, config.success_coef)",
           "with_success_term(dense, successes, 1.0)", "success_coef ignored (always 1)"),
    Mutant("S3", "agentic_vla/rl/rewards.py", "success_coef: float = 1.0", "success_coef: float = 0.0",
           "default success_coef 1 -> 0"),
    Mutant("S4", "agentic_vla/rl/rewards.py", "with_success_term(dense, successes, config.success_coef)",
           "with_success_term(dense, ~successes, config.success_coef)", "the term rewards failures"),
    # --- Language-Guided Exploration's probability (agentic_vla/critics/exploration.py)
    Mutant("E1", "agentic_vla/critics/exploration.py", "p_max * math.exp(-lam * r_bar)", "p_max * math.exp(lam * r_bar)",
           "p = p_max * exp(+lambda * R_bar)"),
    Mutant("E2", "agentic_vla/critics/exploration.py", "p_max * math.exp(-lam * r_bar)", "math.exp(-lam * r_bar)",
           "p_max dropped"),
    Mutant("E3", "agentic_vla/critics/exploration.py", "r_bar = 0.0 if recent_reward is None",
           "r_bar = 1.0 if recent_reward is None", "no reward yet counts as R_bar = 1"),
    # --- R_bar per sub-goal (agentic_vla/critics/exploration.py, K from tasks/explore.py)
    Mutant("B1", "agentic_vla/critics/exploration.py", "return float(np.mean(rewards)) / n_subgoals", "return float(np.mean(rewards))",
           "R_bar not divided by K"),
    Mutant("B2", "tasks/explore.py", "return max(1, len(requests[0].subgoals or ()))", "return 1",
           "K = 1 for a dense reward too"),
    Mutant("B3", "tasks/explore.py", "if not scores_progress or not requests:", "if not requests:",
           "the binary reward divided by the sub-goals"),
    # --- LGE on a base not trained with suggestions (tasks/explore.py, agentic_vla/policy/protocol.py)
    Mutant("Q1", "tasks/explore.py", "if follows_suggestions(policy):", "if True:",
           "an untrained base explores whatever untrained_base says"),
    Mutant("Q2", "tasks/explore.py", "if follows_suggestions(policy):", "if not follows_suggestions(policy):",
           "gating inverted"),
    Mutant("Q3", "tasks/explore.py", 'if explorer.untrained_base == "refuse":', 'if explorer.untrained_base == "allow":',
           "allow refuses"),
    Mutant("Q4", "tasks/explore.py", "return explorer, LGE_ALLOWED", "return None, LGE_ALLOWED",
           "allow turns LGE off"),
    Mutant("Q5", "agentic_vla/critics/exploration.py", 'untrained_base: str = "disable"',
           'untrained_base: str = "allow"', "default untrained_base disable -> allow"),
    Mutant("Q6", "agentic_vla/policy/protocol.py", '"trained_with_suggestions", False)',
           '"trained_with_suggestions", True)', "a policy without the flag counts as trained"),
    Mutant("Q7", "agentic_vla/policy/protocol.py", "    if answer is None:\n", "    if True:\n",
           "a backend's own answer ignored"),
    # --- the warm start's softmax weights (memory_store/mixing.py)
    Mutant("W1", "memory_store/mixing.py", "dtype=np.float64) / tau", "dtype=np.float64) * tau", "cos * tau, not cos / tau"),
    Mutant("W2", "memory_store/mixing.py", "np.exp(logits - logits.max())", "np.exp(logits.max() - logits)",
           "softmax of minus the similarity"),
    Mutant("W3", "memory_store/mixing.py", "np.exp(logits - logits.max())", "np.exp(logits - logits.min())",
           "softmax shifted by the minimum logit"),
    Mutant("W4", "memory_store/mixing.py", "return weights / weights.sum()", "return weights / weights.max()",
           "mixing weights not normalised"),
    # --- prune's greedy coverage and its tie-breaks (memory_store/prune.py)
    Mutant("P1", "memory_store/prune.py", "-float(quality[j]), -int(ids[j]), j)", "float(quality[j]), -int(ids[j]), j)",
           "ties go to the lower success rate"),
    Mutant("P2", "memory_store/prune.py", "-float(quality[j]), -int(ids[j]), j)", "-float(quality[j]), int(ids[j]), j)",
           "ties go to the older entry"),
    Mutant("P3", "memory_store/prune.py", "served *= quality[rows].astype(np.float32)", "served *= 1.0",
           "coverage not weighted by success"),
]

# The fast lane that must kill them: seconds per file, no environments, no Prefect server.
TEST_FILES = [
    "tests/rl/test_advantages.py",
    "tests/rl/test_grpo_loss.py",
    "tests/rl/test_filter_bounds.py",
    "tests/rl/test_update_direction.py",
    "tests/rl/test_bandit_learning.py",
    "tests/rl/test_recipe_mechanics.py",
    "tests/rl/test_update.py::test_only_executed_chunk_positions_are_credited",
    "tests/rl/test_update.py::test_grpo_config_validates_itself",
    "tests/rl/test_update.py::test_grpo_config_defaults_follow_the_paper_and_simplevla_rl",
    "tests/rl/test_rewards.py",
    "tests/rl/test_capability.py",
    "tests/rl/test_ars_direction.py",
    "tests/rl/test_weight_schedules.py",
    "tests/critics/test_suggestion_frequency.py",
    "tests/critics/test_lge_gate.py",
    # The unit tests of an integration module (its others train bases and run the adapt flow).
    "tests/critics/test_lge_gating.py::test_a_backend_answers_for_itself_and_an_unknown_one_counts_as_not_trained",
    "tests/critics/test_lge_gating.py::test_p_uses_r_bar_per_subgoal",
    "tests/critics/test_lge_gating.py::test_explore_rollouts_divides_by_the_runs_subgoals_and_by_one_for_the_binary_reward",
    "tests/memory_store/test_memory_retrieval.py",
    "tests/memory_store/test_warm_start_direction.py",
    "tests/memory_store/test_memory_prune.py",
    "tests/memory_store/test_prune_ties.py",
]
DESELECT = "not postgresql"  # the same code on SQLite; a PostgreSQL cluster costs seconds per run

# Survivors that are not bugs, with the reason; a survivor missing here fails the run.
SURVIVORS = {
    "W3": "Equivalent mutant: softmax is invariant to a constant shift of its logits, and subtracting the "
          "minimum instead of the maximum cannot overflow for cosines in [-1, 1] and tau >= 1e-2 "
          "(exp(2 / tau) <= e^200 < 1e308); the max is there for numerical safety at smaller tau only.",
}


def snapshot(target: Path, worktree: bool, commit: str) -> str:
    """Unpack the repository into ``target``; returns a description of what was copied."""
    if worktree:
        listed = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, check=True,
                                capture_output=True).stdout.decode().split("\0")
        for rel in filter(None, listed):
            src = REPO / rel
            if src.is_file():
                (target / rel).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, target / rel)
        return "working tree (tracked and untracked, not ignored)"
    archive = subprocess.run(["git", "archive", "--format=tar", commit], cwd=REPO, check=True, capture_output=True)
    subprocess.run(["tar", "-x", "-C", str(target)], input=archive.stdout, check=True)
    return "git archive HEAD"


def _env(root: Path) -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1",  # no stale .pyc of a mutant
               PREFECT_SERVER_ANALYTICS_ENABLED="false", HF_HUB_OFFLINE="1")
    return env


def check_imports(root: Path) -> None:
    """The copy's packages, not the checkout's (an editable install points there), must be imported."""
    code = "import agentic_vla, tasks, memory_store; print(agentic_vla.__file__, tasks.__file__, memory_store.__file__)"
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=_env(root), check=True, capture_output=True,
                         text=True).stdout.split()
    wrong = [path for path in out if not Path(path).resolve().is_relative_to(root.resolve())]
    if wrong:
        raise SystemExit(f"the test run would import {wrong} instead of the copy in {root}")


def run_tests(root: Path, timeout: float, tests: list[str], stop_first: bool = True) -> tuple[str, list[str], float]:
    """(outcome "passed" | "failed" | "timeout", the failing tests, seconds)."""
    command = [sys.executable, "-m", "pytest", *(["-x"] if stop_first else []), "-q", "-p", "no:cacheprovider",
               "-o", "addopts=", "-rfE", "-k", DESELECT, *tests]
    start = time.perf_counter()
    process = subprocess.Popen(command, cwd=root, env=_env(root), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               text=True, start_new_session=True)
    try:
        output, _ = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)  # pytest and any child it started
        process.communicate()
        return "timeout", [], time.perf_counter() - start
    elapsed = time.perf_counter() - start
    if process.returncode == 0:
        return "passed", [], elapsed
    failed = re.findall(r"^(?:FAILED|ERROR) (\S+)", output, flags=re.MULTILINE)
    return "failed", failed or [f"pytest exit {process.returncode}: {output.strip()[-300:]}"], elapsed


def apply(root: Path, mutant: Mutant) -> tuple[str, int, str, str] | None:
    """Write the mutant into the copy; returns (original text, line, original line, mutated line),
    None when the fragment does not occur exactly once."""
    path = root / mutant.file
    text = path.read_text()
    if text.count(mutant.original) != 1:
        return None
    at = text.index(mutant.original)
    line = text.count("\n", 0, at) + 1
    mutated = text.replace(mutant.original, mutant.mutated)
    path.write_text(mutated)
    return text, line, text.splitlines()[line - 1].strip(), mutated.splitlines()[line - 1].strip()


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in ("torch", "numpy", "pytest", "prefect", "faiss-cpu", "SQLAlchemy"):
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "not installed"
    return found


def git_head() -> str:
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    return head or "unknown"


def render_markdown(report: dict) -> str:
    s = report["summary"]
    lines = [
        "# Mutation spot check of the core formulas",
        "",
        f"Generated by `{report['command']}` (ops/mutation.py) on {report['started_at']}: "
        f"{s['killed']} of {s['applied']} mutants killed, {s['survived']} survived"
        + (f", {s['not_applied']} not applied" if s["not_applied"] else "") + ".",
        "",
        f"- Source: {report['source']} at commit `{report['commit'][:12]}`, copied to a temporary folder.",
        f"- Machine: {report['machine']['node']} ({report['machine']['platform']}, {report['machine']['cpus']} CPUs), "
        f"one torch thread per process.",
        "- Versions: " + ", ".join(f"{k} {v}" for k, v in report["versions"].items()) + ".",
        f"- Wall time: {report['wall_s']:.0f} s in all; the unmutated baseline ran the lane in "
        f"{report['baseline_s']:.1f} s; per-mutant timeout {report['timeout_s']:.0f} s.",
        f"- Test lane (`pytest {'-x ' if report['stop_first'] else ''}-k \"{report['deselect']}\"`"
        + (", so *killed by* names the first failing test" if report["stop_first"] else ", every failing test listed")
        + "): "
        + ", ".join(f"`{t}`" for t in report["test_files"]) + ".",
        "",
        "| id | file:line | original | mutated | result | killed by | s |",
        "|---|---|---|---|---|---|---|",
    ]
    for m in report["mutants"]:
        where = f"{m['file']}:{m['line']}" if m["line"] else m["file"]
        cells = [m["id"], where, f"`{m['original_line']}`", f"`{m['mutated_line']}`", m["status"],
                 ", ".join(m["failed_tests"]) or (m["killed_by"] or ""), f"{m['wall_s']:.1f}"]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    survivors = [m for m in report["mutants"] if m["status"] == "survived"]
    lines += ["", "## Survivors", ""]
    if not survivors:
        lines.append("None.")
    for m in survivors:
        lines.append(f"- **{m['id']}** ({m['what']}): {m['explanation'] or 'UNEXPLAINED: add a test that kills it.'}")
    missing = [m for m in report["mutants"] if m["status"] == "not applied"]
    if missing:
        lines += ["", "## Not applied", "", "Their fragment no longer occurs exactly once; update `MUTANTS`:", ""]
        lines += [f"- **{m['id']}** in {m['file']}: `{m['original']}`" for m in missing]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", nargs="+", metavar="ID", help="run only these mutants; the report goes to stdout")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds per mutant (default 120)")
    parser.add_argument("--worktree", action="store_true", help="copy the working tree instead of HEAD")
    parser.add_argument("--out", type=Path, default=RESULTS, help="report folder (default results/mutation)")
    parser.add_argument("--tests", nargs="+", metavar="TEST", help="run these tests instead of TEST_FILES "
                        "(the report goes to stdout)")
    parser.add_argument("--all-failures", action="store_true", help="no -x: list every test a mutant fails")
    args = parser.parse_args(argv)
    mutants = [m for m in MUTANTS if not args.only or m.id in args.only]
    if args.only and len(mutants) != len(set(args.only)):
        parser.error(f"unknown mutant id in {args.only}; known: {[m.id for m in MUTANTS]}")

    tests, stop_first = args.tests or TEST_FILES, not args.all_failures
    to_stdout = bool(args.only or args.tests or args.all_failures)  # a partial run never replaces the report
    started = datetime.now(timezone.utc)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="mutation-") as tmp:
        root = Path(tmp)
        commit = git_head()  # the commit copied and reported: others may commit while the mutants run
        source = snapshot(root, args.worktree, commit)
        check_imports(root)
        outcome, failing, baseline = run_tests(root, args.timeout, tests, stop_first)
        if outcome != "passed":
            raise SystemExit(f"the unmutated copy does not pass the lane ({outcome}: {failing}); fix that first")
        print(f"baseline passed in {baseline:.1f} s", flush=True)
        rows = []
        for mutant in mutants:
            applied = apply(root, mutant)
            row = {**asdict(mutant), "line": None, "original_line": mutant.original, "mutated_line": mutant.mutated,
                   "status": "not applied", "killed_by": None, "failed_tests": [], "wall_s": 0.0, "explanation": None}
            if applied is not None:
                text, row["line"], row["original_line"], row["mutated_line"] = applied
                try:
                    outcome, failing, elapsed = run_tests(root, args.timeout, tests, stop_first)
                finally:
                    (root / mutant.file).write_text(text)
                row["wall_s"] = round(elapsed, 2)
                row["status"] = "survived" if outcome == "passed" else "killed"
                row["killed_by"] = "timeout" if outcome == "timeout" else (failing[0] if failing else None)
                row["failed_tests"] = failing
                if row["status"] == "survived":
                    row["explanation"] = SURVIVORS.get(mutant.id)
            rows.append(row)
            print(f"{mutant.id:4} {row['status']:11} {row['wall_s']:6.1f} s  {', '.join(row.get('failed_tests') or [])}",
                  flush=True)

    applied_rows = [r for r in rows if r["status"] != "not applied"]
    report = {
        "command": " ".join([".venv/bin/python -m ops.mutation", *(argv if argv is not None else sys.argv[1:])]).strip(),
        "started_at": started.isoformat(timespec="seconds"),
        "source": source,
        "commit": commit,
        "machine": {"node": platform.node(), "platform": platform.platform(), "cpus": os.cpu_count(),
                    "processor": platform.machine()},
        "versions": versions(),
        "test_files": tests,
        "deselect": DESELECT,
        "stop_first": stop_first,
        "timeout_s": args.timeout,
        "baseline_s": round(baseline, 2),
        "wall_s": round(time.perf_counter() - t0, 1),
        "summary": {"mutants": len(rows), "applied": len(applied_rows),
                    "killed": sum(r["status"] == "killed" for r in rows),
                    "survived": sum(r["status"] == "survived" for r in rows),
                    "not_applied": len(rows) - len(applied_rows),
                    "unexplained_survivors": [r["id"] for r in rows if r["status"] == "survived" and not r["explanation"]]},
        "mutants": rows,
    }
    markdown = render_markdown(report)
    if to_stdout:
        print(markdown)
    else:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "mutation.json").write_text(json.dumps(report, indent=2) + "\n")
        (args.out / "mutation.md").write_text(markdown)
        print(f"wrote {args.out / 'mutation.json'} and {args.out / 'mutation.md'}")
    if report["summary"]["not_applied"]:
        return 2
    return 1 if report["summary"]["unexplained_survivors"] else 0


if __name__ == "__main__":
    sys.exit(main())
