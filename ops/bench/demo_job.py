"""The README's main job, run as the README runs it, timed per stage.

    python -m ops.bench.demo_job [--work-dir runs/bench-demo] [--out results/demo/demo_job.json]
                                 [-- extra `agentic-vla demo` flags]

Runs ``.venv/bin/agentic-vla demo`` in a subprocess with a fresh run folder and a fresh demo cache
(so that demo collection is part of the time, as on a new machine), then records the command, the
machine, versions, the wall time of each stage (from the run's ``demo_result.json``), success
before and after on the new task with the number of evaluation episodes, and how much of the CPU
other processes used meanwhile (``/proc/stat`` busy time minus this job's own CPU time), since a
shared machine makes every wall time an upper bound.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

from ops.bench.common import BenchmarkRecord

STAND_INS = ("embedded stand-ins, not the paper's models: TinyVLA policy (not OpenVLA-OFT), rule decomposer "
             "(not an LLM), privileged-state progress critic (stand-in for VLAC), scene critic (stand-in for a VLM)")


def busy_cpu_seconds() -> float:
    """CPU seconds spent outside idle/iowait since boot, all cores together."""
    fields = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def children_cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work-dir", default="runs/bench-demo")
    parser.add_argument("--out", default="results/demo/demo_job.json")
    parser.add_argument("--reuse-demos", action="store_true",
                        help="use the shared demo cache (data/demos) instead of a fresh one: demo collection "
                             "is then not part of the time")
    parser.add_argument("extra", nargs="*", help="extra `agentic-vla demo` flags (after --)")
    args = parser.parse_args()

    stamp = time.strftime("%Y%m%d-%H%M%S")
    work = Path(args.work_dir) / stamp
    cli = Path(sys.executable).with_name("agentic-vla")
    command = [str(cli), "demo", "--run-dir", str(work / "run"), *args.extra]
    if not args.reuse_demos:
        command += ["--data-dir", str(work / "demos")]
    record = BenchmarkRecord("demo_job", notes=STAND_INS)
    record.settings = {"demo_command": " ".join(command), "fresh_demo_cache": not args.reuse_demos}
    if args.reuse_demos:
        record.notes += ("; the expert demos came from the shared cache (data/demos), so the sft_flow stage "
                         "holds no demo collection: a first run collects them too (PLATFORM.md: ~4 s per demo "
                         "per core unloaded)")

    load_before = os.getloadavg()
    busy0, ours0, t0 = busy_cpu_seconds(), children_cpu_seconds(), time.perf_counter()
    log_path = work / "demo.log"
    work.mkdir(parents=True, exist_ok=True)
    with open(log_path, "w") as log:
        code = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT).returncode
    wall = time.perf_counter() - t0
    busy, ours = busy_cpu_seconds() - busy0, children_cpu_seconds() - ours0
    cores = os.cpu_count() or 1
    others = max(0.0, busy - ours)
    record.results["exit_code"] = code
    record.results["wall_time_s"] = round(wall, 1)
    record.results["cpu"] = {
        "cores": cores, "job_cpu_s": round(ours, 1), "other_processes_cpu_s": round(others, 1),
        "other_processes_share_of_machine": round(others / (cores * wall), 3),
        "load_average_before": [round(v, 2) for v in load_before],
        "load_average_after": [round(v, 2) for v in os.getloadavg()],
    }
    record.results["log"] = str(log_path)
    if code != 0:
        record.notes += f"; the demo exited with code {code}, see {log_path}"
        record.write(args.out)
        print(log_path.read_text()[-3000:])
        raise SystemExit(code)

    summary = json.loads((work / "run" / "demo_result.json").read_text())
    keep = ("pretrain_tasks", "demos_per_task", "task", "instruction", "success_before", "success_after",
            "eval_episodes", "eval_init_states", "train_eval_overlap", "iterations", "rollouts_per_iteration",
            "max_steps", "subgoals", "memory_entry", "memory", "stages_s", "ui")
    record.results["demo"] = {k: summary[k] for k in keep}
    shared = record.results["cpu"]["other_processes_share_of_machine"]
    if shared > 0.05:
        record.notes += (f"; other processes shared the CPU during the run ({100 * shared:.0f}% of the "
                         f"{cores} cores' time), so the wall times are upper bounds for the job alone")
    record.write(args.out, markdown=markdown(record.results, record.notes))


def markdown(results: dict, notes: str) -> str:
    demo, cpu = results["demo"], results["cpu"]
    before = demo["success_before"]
    n = demo["eval_episodes"]
    stages = "\n".join(f"| {k} | {v:.0f} |" for k, v in demo["stages_s"].items())
    return (
        f"# The main job: `agentic-vla demo`\n\n"
        f"Pre-trained on {', '.join(demo['pretrain_tasks'])} ({demo['demos_per_task']} expert demos each), "
        f"adapted to the new task **{demo['task']}** (\"{demo['instruction']}\") with ARS + LGE + Experience "
        f"Memory: {demo['iterations']} GRPO iterations x {demo['rollouts_per_iteration']} rollouts, episodes "
        f"capped at {demo['max_steps']} steps.\n\n"
        f"| success on the new task | episodes | initial states |\n|---|---|---|\n"
        f"| before (base) {'-' if before is None else f'{before:.2f}'} -> after {demo['success_after']:.2f} | {n} | "
        f"0..{n - 1}, the same before and after; training groups also started from "
        f"{demo['train_eval_overlap'] or 'none of them'} |\n\n"
        f"Memory: {demo['memory']}.\n\n"
        f"| stage | wall time s |\n|---|---|\n{stages}\n| **whole command** | **{results['wall_time_s']:.0f}** |\n\n"
        f"CPU: {cpu['cores']} cores; this job used {cpu['job_cpu_s']:.0f} CPU-s, other processes "
        f"{cpu['other_processes_cpu_s']:.0f} CPU-s ({100 * cpu['other_processes_share_of_machine']:.0f}% of the "
        f"machine); load average {cpu['load_average_before'][0]:.2f} before, {cpu['load_average_after'][0]:.2f} after.\n\n"
        f"Notes: {notes}.\n"
    )


if __name__ == "__main__":
    main()
