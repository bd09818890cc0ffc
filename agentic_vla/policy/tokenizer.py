"""OpenVLA-style action tokens: each action dimension is cut into ``n_bins`` uniform bins."""

from __future__ import annotations

from typing import Sequence

import torch


class ActionTokenizer:
    """Maps continuous actions in [low, high] to bin ids in [0, n_bins) and back to bin centres.

    Uniform bins of width ``(high - low) / n_bins``; a value is sent to the bin that contains it, so
    decoding to the centre is off by at most half a bin. Values outside [low, high] are clipped
    first (the controller clips them anyway), which puts -1 and +1 (the gripper's only values,
    and saturated position commands) in the two outermost bins.

    ``low`` and ``high`` are one range for every dimension, or one per dimension (the last axis
    of the actions): per-dimension bounds fitted to the demos give a dimension that only spans
    [-0.3, 0.3], as the experts' rotations do, all of its bins instead of 38 of 256.
    """

    def __init__(self, n_bins: int = 256, low: float | Sequence[float] = -1.0, high: float | Sequence[float] = 1.0):
        if n_bins < 2:
            raise ValueError(f"ActionTokenizer needs at least 2 bins, got n_bins={n_bins}")
        self.n_bins = n_bins
        self.low = torch.as_tensor(low, dtype=torch.float32)
        self.high = torch.as_tensor(high, dtype=torch.float32)
        if self.low.shape != self.high.shape or self.low.ndim > 1:
            raise ValueError(f"ActionTokenizer needs low and high of one shape, scalars or one value per "
                             f"dimension; got {tuple(self.low.shape)} and {tuple(self.high.shape)}")
        if not bool((self.high > self.low).all()):
            raise ValueError(f"ActionTokenizer needs high > low, got low={low}, high={high}")
        self.bin_width = (self.high - self.low) / n_bins

    def encode(self, actions) -> torch.Tensor:
        """Continuous actions (any shape; with per-dimension bounds, ``(..., action_dim)``) -> long
        token ids of the same shape."""
        actions = torch.as_tensor(actions, dtype=torch.float32)
        scaled = (torch.minimum(torch.maximum(actions, self.low), self.high) - self.low) / self.bin_width
        # ``high`` itself would land in bin n_bins: it belongs to the last bin.
        return scaled.floor().long().clamp(0, self.n_bins - 1)

    def decode(self, tokens) -> torch.Tensor:
        """Token ids -> float32 bin centres."""
        tokens = torch.as_tensor(tokens)
        if tokens.dtype.is_floating_point:
            raise TypeError("ActionTokenizer.decode takes integer token ids")
        return (self.low.to(tokens.device) + (tokens.to(torch.float32) + 0.5) * self.bin_width.to(tokens.device))

    def __repr__(self) -> str:
        return f"ActionTokenizer(n_bins={self.n_bins}, low={self.low.tolist()}, high={self.high.tolist()})"
