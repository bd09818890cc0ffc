"""Helpers that publish what a researcher wants to see in the Prefect UI as artifacts.

Artifacts must be created inside a flow or task run; outside one (plain-function use, tests
without Prefect) these helpers do nothing, so stage functions can call them unconditionally.
Images are embedded in Markdown as data URIs, because an image artifact needs a URL the browser
can fetch and runs are local files; the files themselves stay in the run folder.
"""

from __future__ import annotations

import base64
import re
from pathlib import Path

from prefect.context import FlowRunContext, TaskRunContext


def _in_run() -> bool:
    return FlowRunContext.get() is not None or TaskRunContext.get() is not None


def artifact_key(text: str) -> str:
    """Prefect keys allow lowercase letters, digits and dashes only."""
    return re.sub(r"-+", "-", re.sub(r"[^a-z0-9-]", "-", text.lower())).strip("-")[:100]


def publish_table(rows: list[dict], key: str, description: str) -> None:
    if _in_run() and rows:
        from prefect.artifacts import create_table_artifact
        create_table_artifact(rows, key=artifact_key(key), description=description)


def publish_markdown(markdown: str, key: str, description: str) -> None:
    if _in_run():
        from prefect.artifacts import create_markdown_artifact
        create_markdown_artifact(markdown, key=artifact_key(key), description=description)


def publish_media(path: str | Path, key: str, title: str, mime: str = "image/png") -> None:
    """A PNG plot or GIF video, embedded, with the path of the file on disk."""
    path = Path(path)
    encoded = base64.b64encode(path.read_bytes()).decode()
    publish_markdown(f"### {title}\n\n![{title}](data:{mime};base64,{encoded})\n\nFile: `{path}`", key, title)


def publish_progress(fraction: float, key: str, description: str):
    """Create a progress artifact and return a function that updates it (0..100)."""
    if not _in_run():
        return lambda value: None
    from prefect.artifacts import create_progress_artifact, update_progress_artifact
    artifact_id = create_progress_artifact(progress=fraction, key=artifact_key(key), description=description)
    return lambda value: update_progress_artifact(artifact_id=artifact_id, progress=float(value))
