"""OpenVLA-style action tokens: each action dimension is cut into ``n_bins`` uniform bins."""

from __future__ import annotations

import torch


class ActionTokenizer:
    """Maps continuous actions in [low, high] to bin ids in [0, n_bins) and back to bin centres.

    Uniform bins of width ``(high - low) / n_bins``; a value is sent to the bin that contains it, so
    decoding to the centre is off by at most half a bin. Values outside [low, high] are clipped
    first (the controller clips them anyway), which puts -1 and +1 (the gripper's only values,
    and saturated position commands) in the two outermost bins.
    """

    def __init__(self, n_bins: int = 256, low: float = -1.0, high: float = 1.0):
        if n_bins < 2:
            raise ValueError(f"ActionTokenizer needs at least 2 bins, got n_bins={n_bins}")
        if not high > low:
            raise ValueError(f"ActionTokenizer needs high > low, got low={low}, high={high}")
        self.n_bins = n_bins
        self.low = float(low)
        self.high = float(high)
        self.bin_width = (self.high - self.low) / n_bins

    def encode(self, actions) -> torch.Tensor:
        """Continuous actions (any shape) -> long token ids of the same shape."""
        actions = torch.as_tensor(actions, dtype=torch.float32)
        scaled = (actions.clamp(self.low, self.high) - self.low) / self.bin_width
        # ``high`` itself would land in bin n_bins: it belongs to the last bin.
        return scaled.floor().long().clamp(0, self.n_bins - 1)

    def decode(self, tokens) -> torch.Tensor:
        """Token ids -> float32 bin centres."""
        tokens = torch.as_tensor(tokens)
        if tokens.dtype.is_floating_point:
            raise TypeError("ActionTokenizer.decode takes integer token ids")
        return self.low + (tokens.to(torch.float32) + 0.5) * self.bin_width

    def __repr__(self) -> str:
        return f"ActionTokenizer(n_bins={self.n_bins}, low={self.low}, high={self.high})"
