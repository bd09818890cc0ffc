"""Render results/ into docs/results.md and the claims table into the README (generated, not typed).

    python -m ops.bench.render_readme

docs/results.md gets the claims table and every benchmark table, each with the command that made it.
The README gets only the claims table, between its CLAIMS markers, with a link per row to the table
in docs/results.md and to the results file.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

# (results file without suffix, heading, one line on what it measures)
SECTIONS = [
    ("results/experts/expert_success", "Scripted experts: robosuite, libero_object, libero_spatial",
     "Success rate of each task's scripted expert (embedded, privileged state) from initial states 0..N-1; "
     "the environment's own check."),
    ("results/experts/expert_success_long_goal", "Scripted experts: libero_goal, libero_10",
     "The same measurement for the suites with articulated objects and multi-step goals."),
    ("results/sft/sft_bench", "SFT base policy, 50 demos vs 1 demo (embedded TinyVLA)",
     "Behaviour cloning on expert demos of the evaluation tasks; greedy decoding; mean and std over seeds."),
    ("results/env_throughput/env_throughput", "Environment throughput",
     "robosuite's own control step against the native one and the bare physics, same process, state and actions."),
    ("results/native_equivalence/native_equivalence", "Native control step: equivalence with robosuite's",
     "Each task's scripted expert on both control paths, and the reference episode replayed on the native one."),
    ("results/demo/demo_job", "Main job: pre-train, then adapt to a new task (`agentic-vla demo`)",
     "The quick start's `agentic-vla demo` as a user runs it, timed per stage; success from the environment's "
     "own check."),
    ("results/demo/demo_job_bc_v3", "Main job on the current base recipe (expert v3, Gaussian bin targets)",
     "`agentic-vla demo`, seed 0, after the base-policy recipe changed; the seed records below predate it."),
    ("results/demo/demo_job_bc_v3_seed1", "Main job on the current base recipe, seed 1",
     "`agentic-vla demo --seed 1` on the same recipe."),
    ("results/demo/demo_job_bc_v3_seed2", "Main job on the current base recipe, seed 2",
     "`agentic-vla demo --seed 2` on the same recipe."),
    ("results/demo/demo_seeds", "Main job over seeds (`agentic-vla demo --seed N`)",
     "Success before and after on the new task's 50 fixed states, one run per seed, with 95% intervals."),
    ("results/recipe/demo_trajectory", "Greedy success along the main job's adapt runs",
     "Each run's checkpoints every 5 iterations, greedy on the 50 fixed states: where learning flattens."),
    ("results/recipe/rollout_temperature", "Rollout temperature against greedy decoding (the demo's base)",
     "How much worse sampled rollouts are than the greedy policy evaluation runs: the recipe's temperature."),
    ("results/recipe/recipe_choices", "GRPO recipe choices, one at a time",
     "Each choice of the recipe against the previous default, same base, task, seeds and rollout budget."),
    ("results/bc_recipe/bc_recipe", "Behaviour-cloning recipe of the base policy (expert v2)",
     "Training steps, receding-horizon execution, DAgger, DART noise and Gaussian bin targets, one at a time, "
     "robosuite/lift, 50 held-out episodes."),
    ("results/bc_recipe/bc_v3_lift", "Behaviour cloning on robosuite/lift with expert v3",
     "One-hot against Gaussian bin targets on the version-3 expert's demos, 50 demos, 50 held-out episodes."),
    ("results/bc_recipe/bc_v3_libero_goal", "Behaviour cloning on libero_goal/0, current recipe",
     "Expert v3, Gaussian bin targets, 50 demos from sampled placements, the 50 fixed states."),
    ("results/bc_recipe/bc_v3_libero_10", "Behaviour cloning on libero_10/0, current recipe",
     "Expert v3, Gaussian bin targets, 50 demos from sampled placements, the 50 fixed states."),
    ("results/bc_recipe/bc_recipe_libero", "Behaviour-cloning recipe on LIBERO",
     "Demos from sampled placements, evaluation on the 50 fixed states: 50 demos, 5000 steps, per suite."),
    ("results/bc_recipe/bc_demo_curve", "Behaviour cloning against the number of demos",
     "The default BC recipe (5000 steps; 8 or 4 actions executed per chunk) on 1, 5, 10 and 50 demos, 50 held-out episodes."),
    ("results/bc_recipe/bc_v6_ingredients", "Behaviour-cloning ingredients on expert v6, paired with the base",
     "Training length, weight averaging, dropout and object offsets, each against the base recipe trained on the "
     "same demos and seed."),
    ("results/bc_recipe/bc_v6_dagger", "DAgger on the robosuite bases, round by round",
     "Each DAgger run against its own policy before the first round, from the demos' start states or fresh "
     "placements, and the same step counts on the demos alone."),
    ("results/bc_recipe/bc_v6_norm_capacity", "Normalisation and a wider trunk on expert v6, paired with the base",
     "Per-dimension action bounds, standardised positions, both, and a 2.55 M-weight trunk, each against the base "
     "recipe on the same demos and seed."),
    ("results/bc_recipe/bc_v6_history", "Observation history on expert v6, paired with the base",
     "The motion since the previous chunk's observation as an input, with and without half the samples' "
     "history dropped in training, each against the base recipe on the same demos and seed."),
    ("results/bc_recipe/bc_v6_dart", "DART demos on expert v6, paired with the base",
     "Demos collected with noise of std 0.1 on the executed translation (the expert's action recorded), alone "
     "and with the object offsets, against the base recipe on the same start states and seeds."),
    ("results/bc_recipe/bc_v6_position_noise", "Training position noise on expert v6, paired with the base",
     "The base recipe's 3 mm Gaussian noise on the gripper and object positions turned off, against the base "
     "recipe on the same demos and seeds (and 1 cm on two tasks)."),
    ("results/bc_recipe/bc_v6_position_noise_curve", "Training position noise against the number of demos",
     "Lift and Stack at 1 and 10 demos with and without the 3 mm position noise, same demos and seed."),
    ("results/bc_recipe/bc_v6_pnoise0_offsets", "No position noise with offset-only objects, against the base",
     "Both pick-and-place ingredients together on the 8 robosuite tasks, paired with the base recipe (seed 0)."),
    ("results/bc_recipe/bc_v6_pnoise0_offsets_vs_pnoise0", "No position noise with offset-only objects, against no noise",
     "The same runs paired with the position noise off alone: what the offsets add to it."),
    ("results/efficiency/efficiency_transfer_floor35", "Efficiency in the main job's setting, advantage std floor 0.35",
     "The full arm of the efficiency-transfer table again, same seeds and bases, with GRPOConfig.adv_std_floor "
     "at a 1-of-8 success contrast's std instead of 0.1."),
    ("results/efficiency/efficiency_transfer_uniform", "Efficiency in the main job's setting, uniform sub-goal weights",
     "The full arm again, same seeds and bases, with w_k = 1/K (RewardConfig kind uniform) instead of ARS's 1 - c_k."),
    ("results/efficiency/efficiency_transfer_success10", "Efficiency in the main job's setting, success term x10",
     "The full arm again, same seeds and bases, with R = 10 * success + ARS (RewardConfig success_coef 10)."),
    ("results/efficiency/efficiency_transfer_dropfail", "Efficiency in the main job's setting, all-fail groups dropped",
     "The full arm again, same seeds and bases, with the groups in which no episode succeeded dropped "
     "(GRPOConfig all_fail_groups drop, since the default)."),
    ("results/demo/demo_seeds_pnoise0", "Main job without position noise (`agentic-vla demo --position-noise 0`)",
     "Three seeds with the base pre-trained without the 3 mm position noise; the 3 mm runs of the same "
     "setting are the full arm of the efficiency-transfer table."),
    ("results/demo/demo_job_suggestions", "Main job with the suggestion recipe (`agentic-vla demo --suggestions`)",
     "The same job with the base pre-trained to follow suggestions (then the default; now opt-in)."),
    ("results/memory/memory_bench", "Experience Memory",
     "Retrieval, insert, warm start and prune timings of memory_store."),
    ("results/critics/critic_agreement", "Learned progress critic vs the state critic",
     "The demo-trained, observation-only critic against the privileged-state critic on the same states."),
    ("results/suggestions/suggestion_direction", "Suggestion following: robosuite/lift, SFT recipes",
     "Share of the policy's next actions that move the suggested way, by SFT recipe (which part makes it work)."),
    ("results/suggestions/suggestion_direction_libero_object", "Suggestion following: libero_object/0",
     "The same measurement of the recipe on a LIBERO task."),
    ("results/lge_rollouts/lge_rollouts", "Training rollouts with LGE's suggestions acted on",
     "The adapt flow's training draw on one suggestion-recipe base, instruction only against every suggestion acted on."),
    ("results/rollout_throughput/rollout_throughput", "Rollout throughput",
     "The rollout engine with 1 and 2 workers on both control paths against the old raw env, an adapt iteration "
     "on both paths, and where an adapt run's wall time goes."),
    ("results/orchestration/orchestration_overhead", "Orchestration overhead",
     "One adapt run through Prefect against the same stages called as plain functions."),
    # Benchmark protocols (`agentic-vla bench PROTOCOL`, docs/benchmarks.md)
    ("results/main/main", "Table 1: main results per suite",
     "SFT base vs binary-reward GRPO (SimpleVLA-RL) vs ARS + LGE + EM, per LIBERO suite and the robosuite extra suite; "
     "mean and std over seeds."),
    ("results/oneshot/oneshot", "Table 2: one-shot (1 demo per task)",
     "Table 1's comparison with an SFT base trained on a single demo per task."),
    ("results/cross_task/cross_task", "Table 3: cross-task transfer",
     "SFT on LIBERO-Long only, adapted to LIBERO-Object without its demos: success and final progress (state critic)."),
    ("results/efficiency/efficiency", "Table 4: sample efficiency",
     "Iterations and rollouts until a target success rate on LIBERO-Long (the file's criterion is stated under "
     "the table); censored runs shown as > budget."),
    ("results/efficiency/efficiency_transfer", "Table 4's criterion in the main job's setting",
     "The same target and censoring on libero_object/4 from the demo's pre-trained base (the other libero_object "
     "tasks), where the recipe is known to learn: binary GRPO against the full method, 3 seeds."),
    ("results/ablation/ablation", "Table 5: ablation of ARS, LGE and EM",
     "Each component added and removed on LIBERO-Long, same base and rollout budget."),
    ("results/controls/controls", "Table 6: controls at a matched rollout budget",
     "ARS vs uniform, fixed-schedule and learning-progress weights; LGE vs RND and ICM; similarity vs random "
     "retrieval."),
    ("results/decomposition/decomposition", "Sub-goal decomposition",
     "Decomposer output against hand-written oracle sub-goals."),
    ("results/suggestions/suggestions", "Suggestion following",
     "Share of the policy's next actions that move in a suggested direction, with and without the suggestion."),
]
BEGIN, END = "<!-- CLAIMS:BEGIN -->", "<!-- CLAIMS:END -->"
RESULTS_PAGE = Path("docs/results.md")
README = Path("README.md")


def anchor(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")


def section_of(protocol: str) -> tuple[str, str]:
    """(results file stem, heading in docs/results.md) of a benchmark protocol's table."""
    stem = f"results/{protocol}/{protocol}"
    return stem, next(heading for s, heading, _ in SECTIONS if s == stem)


def claims_section(root: Path = Path(".")) -> str:
    """The paper's stated numbers next to this project's, and what ran where the paper used big models."""
    from ops.bench.claims import claims_table
    from ops.bench.protocols.base import BACKENDS

    return ("## The paper's claims against these measurements\n\n"
            "Every number below comes from the embedded stand-ins, not the paper's models: "
            + "; ".join(f"{role.replace('_', ' ')}: {name}" for role, name in BACKENDS.items())
            + ". Success is always the environment's own check. The paper's policy is OpenVLA-OFT, with Llama-3 "
            "decomposing, VLAC scoring progress and Qwen3-VL suggesting corrections, at full scale; here the profiles "
            "are cut (each results file lists its cuts), so magnitudes are not comparable; `ops/bench/claims.py` "
            "defines the verdicts.\n\n" + claims_table(root))


def readme_claims(root: Path = Path(".")) -> str:
    """The claims table with a last column linking each row to its table and results file."""
    from ops.bench.claims import CLAIMS, claims_table

    lines = claims_table(root, compact=True).splitlines()
    lines[0] += " details |"
    lines[1] += "---|"
    for i, claim in enumerate(CLAIMS, start=2):
        stem, heading = section_of(claim.protocol)
        lines[i] += f" [table]({RESULTS_PAGE}#{anchor(heading)}), [data]({stem}.md) |"
    return "\n".join(lines) + "\n"


def render(root: Path = Path(".")) -> str:
    """The body of docs/results.md: the claims section, then one section per results file."""
    parts = [claims_section(root)]
    for stem, heading, what in SECTIONS:
        md, js = root / f"{stem}.md", root / f"{stem}.json"
        if not md.exists() or not js.exists():
            protocol = Path(stem).name
            how = (f": `agentic-vla bench {protocol} --profile quick` writes it" if protocol == Path(stem).parent.name
                   else "")
            parts.append(f"## {heading}\n\nNot measured yet (`{stem}.json` is missing){how}.\n")
            continue
        meta = json.loads(js.read_text())
        body = re.sub(r"^<!--.*?-->\n", "", md.read_text(), flags=re.S)
        body = re.sub(r"^#+ (.*)$", r"**\1**", body, flags=re.M)  # the page owns the heading levels
        machine = meta.get("machine", {})
        parts.append(
            f"## {heading}\n\n{what}\n\n{body.strip()}\n\n"
            f"<sub>`{meta.get('command', '?')}`, {meta.get('started_utc', '?')}, wall time "
            f"{meta.get('wall_time_s', '?')} s{' (' + meta['resumed'] + ')' if meta.get('resumed') else ''}, "
            f"{machine.get('cores', '?')} cores ({machine.get('cpu', '?')}); "
            f"source: `{stem}.json`</sub>\n"
        )
    return "\n".join(parts)


def results_page(root: Path = Path(".")) -> str:
    """docs/results.md in full: a header, a list of the sections, then render()'s sections."""
    headings = ["The paper's claims against these measurements"] + [heading for _, heading, _ in SECTIONS]
    toc = "\n".join(f"- [{h}](#{anchor(h)})" for h in headings)
    return ("<!-- generated by `python -m ops.bench.render_readme` from results/; do not edit -->\n"
            "# Results\n\n"
            "Generated from `results/` by `python -m ops.bench.render_readme`; each table names the command "
            "that produced it. All numbers are from the embedded defaults on a 2-core CPU machine. "
            "How the benchmarks run: [benchmarks.md](benchmarks.md).\n\n"
            f"{toc}\n\n{render(root)}")


def main() -> None:
    RESULTS_PAGE.write_text(results_page())
    text = README.read_text()
    start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
    README.write_text(text[:start] + "\n" + readme_claims() + text[end:])


if __name__ == "__main__":
    main()
