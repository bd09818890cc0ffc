"""The README and docs/: the README stays short and keeps what CI runs, docs/results.md and the README's
claims table are what the renderer (ops/bench/render_readme.py) writes, and every relative link resolves."""

import re
from pathlib import Path

import pytest

from ops.bench.claims import CLAIMS
from ops.bench.render_readme import BEGIN, END, SECTIONS, anchor, readme_claims, results_page

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]


def test_readme_is_short_and_keeps_the_ci_commands():
    text = README.read_text()
    assert len(text.encode()) <= 15 * 1024
    # .ci/run runs the README's set-up, then exactly the README's test command.
    ci = [line for line in (ROOT / ".ci/run").read_text().splitlines()
          if line and not line.startswith(("#", "set ", "cd "))]
    assert ci == ["bash ops/setup.sh", ".venv/bin/python -m pytest"]
    start = text.index("```bash", text.index("## Quick start"))
    block = text[start:text.index("\n```", start)].splitlines()[1:]
    assert block[0].startswith("bash ops/setup.sh && ")
    assert block[1].split("#")[0].strip() == ".venv/bin/python -m pytest"


def test_anchor_matches_githubs():
    assert anchor("Table 1: main results per suite") == "table-1-main-results-per-suite"
    assert anchor("Main job over seeds (`agentic-vla demo --seed N`)") == "main-job-over-seeds-agentic-vla-demo---seed-n"
    assert anchor("Native control step: robosuite's") == "native-control-step-robosuites"


def test_results_page_has_every_section_even_when_nothing_was_measured(tmp_path):
    page = results_page(tmp_path)
    headings = re.findall(r"^## (.*)$", page, flags=re.M)
    assert headings == ["The paper's claims against these measurements"] + [h for _, h, _ in SECTIONS]
    for heading in headings:
        assert f"(#{anchor(heading)})" in page  # the list at the top links each section
    assert page.count("Not measured yet") == len(SECTIONS)
    assert "`agentic-vla bench ablation --profile quick` writes it" in page


def test_readme_claims_link_each_row_to_its_table_and_data(tmp_path):
    rows = readme_claims(tmp_path).splitlines()[2:]
    assert len(rows) == len(CLAIMS)
    page = results_page(tmp_path)
    for row, claim in zip(rows, CLAIMS):
        link = re.search(r"\[table\]\(docs/results\.md#([^)]*)\), \[data\]\(([^)]*)\)", row)
        assert link, row
        assert f"](#{link.group(1)})" in page
        assert link.group(2) == f"results/{claim.protocol}/{claim.protocol}.md"


def test_generated_files_are_up_to_date():
    """docs/results.md and the README's claims table are the renderer's output for results/ as committed."""
    stale = "stale: run `python -m ops.bench.render_readme` after changing results/ or ops/bench/claims.py"
    assert (ROOT / "docs/results.md").read_text() == results_page(ROOT), stale
    text = README.read_text()
    assert text[text.index(BEGIN) + len(BEGIN):text.index(END)] == "\n" + readme_claims(ROOT), stale


def _anchors(page: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {anchor(h.strip()) for h in re.findall(r"^#+ (.*)$", text, flags=re.M)}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_resolve(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+:", target):
            continue  # http(s), mailto
        path, _, frag = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f"{page.name}: {target}"
        if frag and dest.suffix == ".md":
            assert frag in _anchors(dest), f"{page.name}: {target}"
