"""Suggestion following: does a suggestion move the policy's next action in the suggested direction?

    python -m ops.bench.suggestion_direction [--tasks robosuite/lift] [--demos 30] [--steps 1500]
                                             [--n-states 10] [--rollout-steps 8 24] [--fraction 0.5]

Benchmark protocol 8 (`suggestions`). From held-out initial states, and from states reached along
the policy's own instruction-only rollouts, the policy is asked, greedily, for its next action chunk
under four prompts, for each direction d in {left, right, forward, back, up, down}:

* ``instruction_only``: no suggestion (what evaluation always does);
* ``suggested``: the scene critic's phrase for d ("move the gripper left toward the cube"; while the
  gripper is closed, "move the cube left", "lift the cube up"), from ``motion_phrase``;
* ``opposite``: the phrase for -d (a mismatched suggestion);
* ``orthogonal``: the phrases of the four directions perpendicular to d (a neutral one along d).

For each it records the share of first actions (and of chunk means) whose translation has a
positive projection on d's world-frame unit vector (forward +x, left +y, up +z), and the mean
projection (action units; 1 ~ 12.5 mm/step). ``main`` trains TinyVLA variants that differ only in
their demos (plain or perturbed, ``agentic_vla.experts.perturb``) and in hindsight relabelling
(``suggestion_fraction``), so that an effect is attributable, and writes
results/suggestions/suggestion_direction.{json,md}.

Embedded stand-ins only: TinyVLA (low-dim), scripted experts, the scene critic's vocabulary.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from agentic_vla.critics.exploration import direction_from_text, motion_phrase
from agentic_vla.envs import EnvConfig, get_task, make_env
from agentic_vla.experts.perturb import DIRECTIONS
from agentic_vla.policy.batch import collate
from agentic_vla.policy.relabel import hindsight_suggestions, instructed_objects

SUGGESTED_DIRECTIONS = ("left", "right", "forward", "back", "up", "down")
CONDITIONS = ("instruction_only", "suggested", "opposite", "orthogonal")
OPPOSITE = {"left": "right", "right": "left", "forward": "back", "back": "forward", "up": "down", "down": "up"}
METRICS = ("follow_first", "follow_chunk", "proj_first", "proj_chunk")


def direction_phrase(direction: str, instruction: str, object_names: list[str], holding: bool) -> str:
    """The scene critic's words for moving in ``direction`` (a key of ``DIRECTIONS``) in this scene."""
    thing, target = instructed_objects(instruction, list(object_names))
    return motion_phrase(np.asarray(DIRECTIONS[direction]), thing or "object", target, holding=holding)[0]


def held_out_init_states(task_name: str, n_states: int) -> list[int]:
    """Initial states no demo is collected from: robosuite placement seeds from 100000 (evaluation's
    range), LIBERO's last ``n_states`` of its 50 (demos use the first ones)."""
    spec = get_task(task_name)
    if spec.n_init_states is None:
        return [100000 + i for i in range(n_states)]
    if n_states > spec.n_init_states:
        raise ValueError(f"{task_name} has {spec.n_init_states} initial states; {n_states} were asked for")
    return list(range(spec.n_init_states - n_states, spec.n_init_states))


def probe_states(policy, task_name: str, init_states: list[int], rollout_steps: tuple[int, ...] = (),
                 env_config: EnvConfig | None = None) -> list[dict]:
    """Observations to probe: each initial state, then the states the policy's own greedy,
    instruction-only rollout reaches after each of ``rollout_steps`` env steps (fewer when the
    episode ends first). ``holding``: the last executed gripper command closes."""
    env = make_env(task_name, env_config or EnvConfig())
    n_exec = policy.config.n_action_steps
    states = []
    try:
        for index in init_states:
            obs, _ = env.reset(init_state_index=index)
            states.append({"source": "initial", "init_state": index, "step": 0, "obs": obs, "holding": False})
            if not rollout_steps:
                continue
            wanted, step, grip, done = sorted(set(rollout_steps)), 0, -1.0, False
            while wanted and not done:
                batch = collate([obs], [env.object_names], [env.task.instruction])
                chunk = policy.act(batch, greedy=True).actions[0].cpu().numpy()
                for action in chunk[:n_exec]:
                    obs, _reward, terminated, truncated, _ = env.step(action)
                    step, grip, done = step + 1, float(action[6]), terminated or truncated
                    if wanted and step == wanted[0]:
                        states.append({"source": "rollout", "init_state": index, "step": step, "obs": obs,
                                       "holding": grip > 0})
                        wanted.pop(0)
                    if done:
                        break
        for s in states:
            s["object_names"], s["instruction"] = list(env.object_names), env.task.instruction
    finally:
        env.close()
    return states


def _actions(policy, states: list[dict], batch_size: int = 256) -> tuple[np.ndarray, list[dict[str, str]]]:
    """Greedy chunks (S, 1 + len(DIRECTIONS), H, 7): row 0 instruction only, row 1 + k the phrase of
    the k-th direction; and each state's phrases."""
    rows, phrases = [], []
    for s in states:
        said = {d: direction_phrase(d, s["instruction"], s["object_names"], s["holding"]) for d in DIRECTIONS}
        phrases.append(said)
        rows += [(s, None)] + [(s, said[d]) for d in DIRECTIONS]
    out = []
    for i in range(0, len(rows), batch_size):
        part = rows[i:i + batch_size]
        batch = collate([s["obs"] for s, _ in part], [s["object_names"] for s, _ in part],
                        [s["instruction"] for s, _ in part], [text for _, text in part])
        out.append(policy.act(batch, greedy=True).actions.cpu().numpy())
    actions = np.concatenate(out).reshape(len(states), 1 + len(DIRECTIONS), *out[0].shape[1:])
    return actions, phrases


def _metrics(first: np.ndarray, chunk: np.ndarray) -> dict:
    """first, chunk: projections on the direction (n,): shares positive and means."""
    return {"follow_first": float(np.mean(first > 0)), "follow_chunk": float(np.mean(chunk > 0)),
            "proj_first": float(np.mean(first)), "proj_chunk": float(np.mean(chunk)), "n": int(len(first))}


def _summarise(actions: np.ndarray, directions: tuple[str, ...]) -> dict:
    """Per direction and over all of them, the metrics of each condition (see the module doc)."""
    keys = list(DIRECTIONS)
    first, mean = actions[:, :, 0, :3], actions[:, :, :, :3].mean(axis=2)  # (S, 1 + 6, 3)

    def proj(kind: np.ndarray, row: int, d: str) -> np.ndarray:
        return kind[:, row] @ np.asarray(DIRECTIONS[d])

    per_direction, pooled = {}, {c: ([], []) for c in CONDITIONS}
    for d in directions:
        unit = np.asarray(DIRECTIONS[d])
        rows = {"instruction_only": [0], "suggested": [1 + keys.index(d)], "opposite": [1 + keys.index(OPPOSITE[d])],
                "orthogonal": [1 + k for k, e in enumerate(keys) if abs(np.dot(DIRECTIONS[e], unit)) < 0.5]}
        per_direction[d] = {}
        for condition, which in rows.items():
            f = np.concatenate([proj(first, r, d) for r in which])
            m = np.concatenate([proj(mean, r, d) for r in which])
            per_direction[d][condition] = _metrics(f, m)
            pooled[condition][0].append(f)
            pooled[condition][1].append(m)
    overall = {c: _metrics(np.concatenate(f), np.concatenate(m)) for c, (f, m) in pooled.items()}
    overall["gain"] = {k: overall["suggested"][k] - overall["instruction_only"][k] for k in METRICS}
    return {"per_direction": per_direction, "overall": overall}


def measure_suggestion_following(policy, tasks: list[str], n_states: int = 8,
                                 suggestions: tuple[str, ...] = SUGGESTED_DIRECTIONS, *,
                                 rollout_steps: tuple[int, ...] = (8, 24), env_config: EnvConfig | None = None,
                                 init_states: dict[str, list[int]] | None = None, batch_size: int = 256) -> dict:
    """How often the policy's next action moves in the suggested direction, with the suggestion in
    its prompt vs without it (and with a mismatched or perpendicular one). Greedy decoding.

    Returns ``{"tasks": {task: {"n_states": {source: n}, "by_source": {source: summary}, "all":
    summary, "examples": {direction: phrase}}}, "all": summary, "settings": {...}}`` where a summary is
    ``{"per_direction": {d: {condition: metrics}}, "overall": {condition: metrics, "gain": ...}}``
    and metrics are ``follow_first``/``follow_chunk`` (share of first actions / chunk means with a
    positive projection on d), ``proj_first``/``proj_chunk`` (mean projection) and ``n``.
    """
    unknown = sorted(set(suggestions) - set(DIRECTIONS))
    if unknown or not suggestions:
        raise ValueError(f"suggestions must be directions among {list(DIRECTIONS)}, got {list(suggestions)}")
    if n_states < 1:
        raise ValueError(f"n_states must be at least 1, got {n_states}")
    was_training = policy.training
    policy.eval()
    out, everything = {}, []
    try:
        for task in tasks:
            indices = (init_states or {}).get(task) or held_out_init_states(task, n_states)
            states = probe_states(policy, task, indices, tuple(rollout_steps), env_config)
            actions, phrases = _actions(policy, states, batch_size)
            everything.append(actions)
            sources = sorted({s["source"] for s in states})
            by_source = {src: _summarise(actions[[s["source"] == src for s in states]], tuple(suggestions))
                         for src in sources}
            out[task] = {"init_states": indices, "n_states": dict(Counter(s["source"] for s in states)),
                         "by_source": by_source, "all": _summarise(actions, tuple(suggestions)),
                         "examples": phrases[0]}
    finally:
        policy.train(was_training)
    return {"tasks": out, "all": _summarise(np.concatenate(everything), tuple(suggestions)),
            "settings": {"n_states": n_states, "suggestions": list(suggestions), "rollout_steps": list(rollout_steps),
                         "decoding": "greedy", "conditions": list(CONDITIONS)}}


# ---------------------------------------------------------------------- the benchmark
def relabel_statistics(demos) -> dict:
    """How the hindsight suggestions of a demo set are spread over directions (and grip commands)."""
    texts = hindsight_suggestions(demos, 8)
    counts: Counter = Counter()
    for text in texts:
        if text is None:
            counts["none"] += 1
            continue
        hint = direction_from_text(text)
        if hint is None or not np.any(hint[:3]):
            counts["gripper"] += 1
            continue
        for axis, (neg, pos) in enumerate((("back", "forward"), ("right", "left"), ("down", "up"))):
            if hint[axis]:
                counts[pos if hint[axis] > 0 else neg] += 1
    total = len(texts)
    return {"samples": total, **{k: round(v / total, 4) for k, v in sorted(counts.items())}}


def _fmt(m: dict) -> str:
    return f"{m['follow_first']:.2f} / {m['proj_first']:+.2f}"


def render_markdown(data: dict) -> str:
    # Pooled over the six directions every action is scored along d and along -d, which fixes the
    # instruction-only, orthogonal and opposite columns: they are not shown as if measured.
    lines = ["Share of first actions moving in direction d (positive projection) / mean projection "
             "(action units), greedy, pooled over the 6 directions and all probe states.", "",
             "| variant | demos | suggestion_fraction | task | states | suggested | chunk mean, suggested | success |",
             "|---|---|---|---|---|---|---|---|"]
    for name, v in data["variants"].items():
        for task, r in v["following"]["tasks"].items():
            o = r["all"]["overall"]
            n = ", ".join(f"{k} {c}" for k, c in sorted(r["n_states"].items()))
            success = v.get("success", {}).get(task)
            lines.append(f"| {name} | {v['demos']} | {v['suggestion_fraction']} | {task} | {n} | "
                         f"{_fmt(o['suggested'])} | {o['suggested']['follow_chunk']:.2f} | "
                         f"{'' if success is None else f'{success:.2f}'} |")
    lines += ["", "Not shown, fixed by construction when pooled (each action is scored along d and along -d): "
              "instruction only and the perpendicular phrases give 0.50 / +0.00, the opposite phrase 1 - suggested "
              "and minus its projection (less where an action's projection is exactly 0); the per-direction "
              "instruction-only shares below are the baseline. The JSON keeps every condition."]
    lines += ["", "Per direction (all tasks and probe states), share of first actions moving that way, "
              "suggested vs instruction only:", "",
              "| variant | " + " | ".join(SUGGESTED_DIRECTIONS) + " |", "|---|" + "---|" * len(SUGGESTED_DIRECTIONS)]
    for name, v in data["variants"].items():
        per = v["following"]["all"]["per_direction"]
        lines.append(f"| {name} | " + " | ".join(
            f"{per[d]['suggested']['follow_first']:.2f} vs {per[d]['instruction_only']['follow_first']:.2f}"
            for d in SUGGESTED_DIRECTIONS) + " |")
    lines += ["", "Relabelled suggestions by direction (share of demo steps):", "",
              "| demos | task | samples | " + " | ".join([*SUGGESTED_DIRECTIONS, "gripper", "none"]) + " |",
              "|---|---|---|" + "---|" * (len(SUGGESTED_DIRECTIONS) + 2)]
    for kind, per_task in data["relabel_statistics"].items():
        for task, st in per_task.items():
            lines.append(f"| {kind} | {task} | {st['samples']} | " + " | ".join(
                f"{st.get(k, 0):.2f}" for k in [*SUGGESTED_DIRECTIONS, "gripper", "none"]) + " |")
    s = data["settings"]
    lines += ["", f"Embedded stand-ins (TinyVLA low-dim, scripted experts, scene-critic phrases). {s['demos']} demos "
              f"per task (perturbed: plus {s['branches']} counterfactual branch points per demo, 6 segments each), "
              f"{s['steps']} SFT steps, seed {s['seed']}; '+words': suggestion_encoding='sentence+words'; "
              f"probe states: {s['n_states']} held-out initial "
              f"states per task plus the states the policy's own instruction-only rollout reaches after "
              f"{s['rollout_steps']} steps. success: greedy, {s['success_episodes']} evaluation episodes per task.", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["robosuite/lift"])
    parser.add_argument("--demos", type=int, default=30)
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--fraction", type=float, default=0.5, help="suggestion_fraction of the relabelled variants")
    parser.add_argument("--n-states", type=int, default=10)
    parser.add_argument("--rollout-steps", type=int, nargs="*", default=[8, 24])
    parser.add_argument("--variants", nargs="+",
                        default=["plain+relabel", "perturbed", "perturbed+relabel", "perturbed+relabel+words"])
    parser.add_argument("--branches", type=int, default=2,
                        help="counterfactual branch points per perturbed demo (each: one segment per direction)")
    parser.add_argument("--success-episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1, help="collection processes (the CPU is shared)")
    parser.add_argument("--work-dir", default="runs/bench-suggestions")
    parser.add_argument("--out", default="results/suggestions/suggestion_direction.json")
    args = parser.parse_args()
    torch.set_num_threads(1)

    from agentic_vla.data import read_demos
    from agentic_vla.experts.perturb import PerturbationConfig
    from agentic_vla.policy import TinyVLAPolicy, load_policy
    from agentic_vla.policy.configuration_tiny_vla import TinyVLAConfig
    from agentic_vla.policy.training import TrainConfig, train_supervised
    from ops.bench.common import BenchmarkRecord
    from tasks.collect import collect_demos
    from tasks.evaluate import evaluate_policy

    record = BenchmarkRecord("suggestion_direction",
                             notes="embedded stand-ins: TinyVLA (low-dim) + scripted experts + scene-critic phrases")
    perturbation = PerturbationConfig(branches=args.branches)
    record.settings = vars(args) | {"perturbation": perturbation.to_dict(), "decoding": "greedy",
                                    "obs_mode": "lowdim"}
    work = Path(args.work_dir)
    demos, collection, segments = {}, {}, {}
    for name in args.variants:
        parts = name.split("+")
        if parts[0] not in ("plain", "perturbed") or set(parts[1:]) - {"relabel", "words"}:
            parser.error(f"variant {name!r}: plain|perturbed, then optionally +relabel and/or +words")
    for kind in sorted({v.split("+")[0] for v in args.variants}):
        demos[kind], collection[kind] = [], {}
        for task in args.tasks:
            report = collect_demos(task, args.demos, work / "demos", workers=args.workers, progress=False,
                                   perturbation=perturbation.to_dict() if kind == "perturbed" else None)
            collection[kind][task] = {"path": report.path, "kept": report.kept, "attempted": report.attempted,
                                      "expert_success_rate": report.expert_success_rate,
                                      "wall_time_s": round(report.wall_time_s, 1)}
            demos[kind].append(read_demos(report.path, limit=args.demos))
            if report.branches_path:
                collection[kind][task]["branch_segments"] = report.branches
                segments[task] = read_demos(report.branches_path)
            print(f"demos {kind} {task}: {report.kept}/{report.attempted} successful", flush=True)
    record.results["collection"] = collection
    record.results["relabel_statistics"] = {k: {t: relabel_statistics(d) for t, d in zip(args.tasks, per)}
                                            for k, per in demos.items()}

    variants = {}
    for name in args.variants:
        kind, flags = name.split("+")[0], set(name.split("+")[1:])
        fraction = args.fraction if "relabel" in flags else 0.0
        encoding = "sentence+words" if "words" in flags else "sentence"
        checkpoint = work / "checkpoints" / name.replace("+", "_")
        train = TrainConfig(steps=args.steps, seed=args.seed, suggestion_fraction=fraction)
        torch.manual_seed(args.seed)
        policy = TinyVLAPolicy(TinyVLAConfig(suggestion_encoding=encoding))
        start = time.perf_counter()
        training = [d for per in demos[kind] for d in per]
        if kind == "perturbed":
            training += [s for per in segments.values() for s in per]
        history = train_supervised(policy, training, train, progress=False)
        sft_s = time.perf_counter() - start
        policy.save(checkpoint)
        start = time.perf_counter()
        following = measure_suggestion_following(load_policy(checkpoint), args.tasks, args.n_states,
                                                 rollout_steps=tuple(args.rollout_steps))
        variant = {"demos": kind, "suggestion_fraction": fraction, "suggestion_encoding": encoding,
                   "checkpoint": str(checkpoint),
                   "sft_wall_time_s": round(sft_s, 1), "final_loss": history[-1]["loss"],
                   "final_token_accuracy": history[-1]["token_accuracy"],
                   "measure_wall_time_s": round(time.perf_counter() - start, 1), "following": following}
        if args.success_episodes:
            evaluation = evaluate_policy(policy, args.tasks, args.success_episodes, EnvConfig(), workers=0,
                                         seed=args.seed, checkpoint=str(checkpoint), progress=False)
            variant["success"] = {t.task_name: t.success_rate for t in evaluation.tasks}
        variants[name] = variant
        o = following["all"]["overall"]
        print(f"{name}: sft {sft_s:.0f} s, follow_first instruction-only {o['instruction_only']['follow_first']:.2f} "
              f"suggested {o['suggested']['follow_first']:.2f} opposite {o['opposite']['follow_first']:.2f}; "
              f"success {variant.get('success')}", flush=True)
        record.results["variants"] = variants
        record.write(args.out)  # partial results survive an interrupted run
    data = record.to_dict()
    record.write(args.out, markdown=render_markdown(data["results"] | {"settings": data["settings"]}))


if __name__ == "__main__":
    main()
