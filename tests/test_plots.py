"""agentic_vla.plots.saved_figure: the figure is written where asked, and closed even on error."""

import pytest

from agentic_vla.plots import saved_figure


def test_saved_figure_writes_the_png_and_closes_it(tmp_path):
    import matplotlib.pyplot as plt

    path = tmp_path / "sub" / "plot.png"
    with saved_figure(path, 1, 2, figsize=(4, 2)) as (fig, (left, right)):
        left.plot([0, 1], [1, 0])
        right.plot([0, 1], [0, 1])
    assert path.read_bytes()[:4] == b"\x89PNG" and not plt.get_fignums()
    with pytest.raises(RuntimeError):
        with saved_figure(tmp_path / "never.png") as (fig, ax):
            raise RuntimeError("drawing failed")
    assert not (tmp_path / "never.png").exists() and not plt.get_fignums()
