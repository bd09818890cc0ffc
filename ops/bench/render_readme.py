"""Copy the benchmark tables from results/ into the README's Results section (generated, not typed).

    python -m ops.bench.render_readme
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
     "Raw robosuite/LIBERO stepping against this project's interface, same process and actions."),
    ("results/memory/memory_bench", "Experience Memory",
     "Retrieval, insert, warm start and prune timings of memory_store."),
]
BEGIN, END = "<!-- RESULTS:BEGIN -->", "<!-- RESULTS:END -->"


def render(root: Path = Path(".")) -> str:
    parts = []
    for stem, heading, what in SECTIONS:
        md, js = root / f"{stem}.md", root / f"{stem}.json"
        if not md.exists() or not js.exists():
            parts.append(f"### {heading}\n\nNot measured yet (`{stem}.json` is missing).\n")
            continue
        meta = json.loads(js.read_text())
        body = re.sub(r"^<!--.*?-->\n", "", md.read_text(), flags=re.S)
        body = re.sub(r"^#+ (.*)$", r"**\1**", body, flags=re.M)  # the README owns the heading levels
        machine = meta.get("machine", {})
        parts.append(
            f"### {heading}\n\n{what}\n\n{body.strip()}\n\n"
            f"<sub>`{meta.get('command', '?')}`, {meta.get('started_utc', '?')}, wall time "
            f"{meta.get('wall_time_s', '?')} s, {machine.get('cores', '?')} cores ({machine.get('cpu', '?')}); "
            f"source: `{js}`</sub>\n"
        )
    return "\n".join(parts)


def main() -> None:
    readme = Path("README.md")
    text = readme.read_text()
    start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
    readme.write_text(text[:start] + "\n" + render() + "\n" + text[end:])


if __name__ == "__main__":
    main()
