"""Per-dimension normalisation statistics fitted to demonstrations (LeRobot's ``dataset_stats``).

Two pure functions build the mapping a policy config keeps as ``norm_stats``, so that the
statistics travel in the checkpoint's ``config.json`` (as OpenVLA keeps its ``norm_stats``):

* ``action_bounds``: one [low, high] per action dimension ("min_max": the demos' extremes;
  "q01_q99": their 1st and 99th percentiles, OpenVLA's bounds), which the action tokenizer cuts
  into bins;
* ``state_stats``: mean and std, in metres, of the positions an observation holds (the hand, the
  fingers, each object's table position and its offset from the hand), which the policy
  standardises instead of multiplying by fixed scales. Orientations are left alone: their
  rotation-matrix features already lie in [-1, 1].

Layout (JSON-able)::

    {"action": {"low": [7 floats], "high": [7 floats]},
     "state": {"eef_pos": {"mean": [3], "std": [3]}, "fingers": {...2}, "object_pos": {...3},
               "object_rel_pos": {...3}}}
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from agentic_vla.errors import ConfigError

ACTION_MODES = ("none", "min_max", "q01_q99")
STATE_MODES = ("none", "mean_std")
# name -> (observation key, columns); object rows are pooled over every real object of a scene.
STATE_SLICES = {"eef_pos": ("proprio", slice(0, 3)), "fingers": ("proprio", slice(7, 9)),
                "object_pos": ("object_poses", slice(0, 3)), "object_rel_pos": ("object_poses", slice(7, 10))}
# A dimension that never moves in the demos (or barely): a 1 mm std, not a division by ~0.
MIN_STD = 1e-3
# A constant action dimension gets a range this wide around its value instead of zero width.
MIN_ACTION_RANGE = 1e-2


def action_bounds(actions: np.ndarray, mode: str, limits: tuple[float, float] = (-1.0, 1.0)) -> dict:
    """{"low", "high"}: per-dimension bounds of ``actions`` (N, action_dim) under ``mode``, kept
    inside the controller's ``limits`` (it clips there) and at least ``MIN_ACTION_RANGE`` wide."""
    actions = np.asarray(actions, dtype=np.float64)
    if actions.ndim != 2 or len(actions) == 0:
        raise ValueError(f"action_bounds needs (N, action_dim) actions with N >= 1, got shape {actions.shape}")
    if mode == "min_max":
        low, high = actions.min(axis=0), actions.max(axis=0)
    elif mode == "q01_q99":
        low, high = np.percentile(actions, 1, axis=0), np.percentile(actions, 99, axis=0)
    else:
        raise ConfigError(f"action normalisation must be one of {[m for m in ACTION_MODES if m != 'none']} "
                          f"to fit bounds, got {mode!r}")
    low, high = np.maximum(low, limits[0]), np.minimum(high, limits[1])
    narrow = high - low < MIN_ACTION_RANGE
    centre = (low + high) / 2
    low = np.where(narrow, centre - MIN_ACTION_RANGE / 2, low)
    high = np.where(narrow, centre + MIN_ACTION_RANGE / 2, high)
    return {"low": low.tolist(), "high": high.tolist()}


def state_stats(proprio: Sequence[np.ndarray], object_poses: Sequence[np.ndarray]) -> dict:
    """Mean and std (floored at ``MIN_STD``) of each ``STATE_SLICES`` entry, over the steps of
    every episode given: ``proprio`` (T, 9) and ``object_poses`` (T, n_objects, 14) per episode."""
    arrays = {"proprio": np.concatenate([np.asarray(p, dtype=np.float64) for p in proprio]),
              "object_poses": np.concatenate([np.asarray(o, dtype=np.float64).reshape(-1, 14)
                                              for o in object_poses])}
    out = {}
    for name, (key, columns) in STATE_SLICES.items():
        values = arrays[key][:, columns]
        if len(values) == 0:
            raise ValueError(f"state_stats: no {key} rows to fit {name} on (scenes without objects?)")
        out[name] = {"mean": values.mean(axis=0).tolist(), "std": np.maximum(values.std(axis=0), MIN_STD).tolist()}
    return out


def fit_norm_stats(demos: Sequence, action_mode: str, state_mode: str) -> dict:
    """``norm_stats`` for the modes that are not "none", fitted on ``demos`` (``Demo`` objects)."""
    if not demos:
        raise ValueError("fit_norm_stats needs at least one demo")
    stats: dict = {}
    if action_mode != "none":
        stats["action"] = action_bounds(np.concatenate([d.actions for d in demos]), action_mode)
    if state_mode != "none":
        if state_mode not in STATE_MODES:
            raise ConfigError(f"state normalisation must be one of {list(STATE_MODES)}, got {state_mode!r}")
        stats["state"] = state_stats([d.obs["proprio"] for d in demos], [d.obs["object_poses"] for d in demos])
    return stats


def check_norm_stats(stats: dict, action_mode: str, state_mode: str, action_dim: int, where: str) -> None:
    """Raise a ConfigError naming what is wrong with ``stats`` for these modes (the shape of each
    entry, finite values, high > low, std > 0)."""
    if not isinstance(stats, dict):
        raise ConfigError(f"{where}.norm_stats must be a mapping (see agentic_vla.policy.normalize), got {stats!r}")

    def numbers(value, size: int, name: str) -> list[float]:
        if (not isinstance(value, (list, tuple)) or len(value) != size
                or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)):
            raise ConfigError(f"{where}.norm_stats{name} must be {size} finite numbers, got {value!r}")
        return [float(v) for v in value]

    if action_mode != "none":
        if "action" not in stats:
            raise ConfigError(f"{where}.action_normalization={action_mode!r} but norm_stats has no 'action' bounds: "
                              "fit them with agentic_vla.policy.normalize.fit_norm_stats, or train the policy")
        if not isinstance(stats["action"], dict):
            raise ConfigError(f"{where}.norm_stats['action'] must be a mapping with 'low' and 'high', got {stats['action']!r}")
        low = numbers(stats["action"].get("low"), action_dim, "['action']['low']")
        high = numbers(stats["action"].get("high"), action_dim, "['action']['high']")
        if not all(h > lo for lo, h in zip(low, high)):
            raise ConfigError(f"{where}.norm_stats['action'] needs high > low in every dimension, got {low} and {high}")
    if state_mode != "none":
        if "state" not in stats:
            raise ConfigError(f"{where}.state_normalization={state_mode!r} but norm_stats has no 'state' entry: "
                              "fit it with agentic_vla.policy.normalize.fit_norm_stats, or train the policy")
        if not isinstance(stats["state"], dict):
            raise ConfigError(f"{where}.norm_stats['state'] must be a mapping of {sorted(STATE_SLICES)}, "
                              f"got {stats['state']!r}")
        for name, (_, columns) in STATE_SLICES.items():
            size = columns.stop - columns.start
            entry = stats["state"].get(name)
            if not isinstance(entry, dict):
                raise ConfigError(f"{where}.norm_stats['state'] lacks {name!r} (it needs {sorted(STATE_SLICES)})")
            numbers(entry.get("mean"), size, f"['state'][{name!r}]['mean']")
            if not all(s > 0 for s in numbers(entry.get("std"), size, f"['state'][{name!r}]['std']")):
                raise ConfigError(f"{where}.norm_stats['state'][{name!r}]['std'] must be positive")
