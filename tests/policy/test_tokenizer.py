import numpy as np
import pytest
import torch

from agentic_vla.policy import ActionTokenizer


def test_round_trip_error_is_at_most_half_a_bin():
    tok = ActionTokenizer(n_bins=256, low=-1, high=1)
    values = torch.cat([torch.linspace(-1, 1, 10001), torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, 10000)).float()])
    tokens = tok.encode(values)
    assert tokens.dtype == torch.long and tokens.min() >= 0 and tokens.max() <= 255
    assert (tok.decode(tokens) - values).abs().max() <= tok.bin_width / 2 + 1e-6


def test_edges_and_clipping():
    tok = ActionTokenizer()
    assert tok.encode(torch.tensor([-1.0, 1.0, -5.0, 5.0])).tolist() == [0, 255, 0, 255]
    centres = tok.decode(torch.arange(256))
    assert torch.allclose(centres[[0, -1]], torch.tensor([-1 + 1 / 256, 1 - 1 / 256]))
    assert torch.all(centres.diff() > 0)


def test_shape_is_kept_and_bad_input_is_rejected():
    tok = ActionTokenizer()
    assert tok.encode(np.zeros((2, 8, 7), dtype=np.float32)).shape == (2, 8, 7)
    with pytest.raises(TypeError):
        tok.decode(torch.zeros(3))
    with pytest.raises(ValueError):
        ActionTokenizer(n_bins=1)
