"""One way to draw and save a matplotlib figure (every plot the project writes is a PNG file)."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


@contextmanager
def saved_figure(path: str | Path, nrows: int = 1, ncols: int = 1, *, dpi: int = 110,
                 **subplots: Any) -> Iterator[tuple[Any, Any]]:
    """``with saved_figure(path, figsize=(6, 3)) as (fig, ax): ax.plot(...)``: the figure on the
    Agg backend (no display needed, safe in worker processes), laid out tight and written to
    ``path`` (folders made) when the block ends; closed even when the block raises, so that a
    long benchmark does not accumulate open figures. ``nrows``, ``ncols`` and ``subplots`` go to
    ``plt.subplots``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, axes = plt.subplots(nrows, ncols, **subplots)
    try:
        yield fig, axes
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi)
    finally:
        plt.close(fig)
