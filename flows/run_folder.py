"""What an ``adapt`` run folder belongs to, and writing its small files so that they are complete or absent.

``adapt_config.json`` records the run's settings. Started again on the same folder, a run whose
settings differ in anything but ``RESUMABLE`` is refused with a ConfigError that names the
differences, before anything in the folder is written; so is one asking for fewer iterations than
the folder's newest intact checkpoint holds.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from agentic_vla.errors import ConfigError
from memory_store.fileio import fsync_dir

# Settings a resumed run may change: how many iterations in all, and where its rollouts run.
RESUMABLE = ("iterations", "run_dir", "workers", "rollout_backend", "dask_address")


def check_run_dir(config) -> None:
    """Refuse, with a ConfigError naming what differs, a run folder that belongs to another run or
    holds more iterations than asked for. Reads only: call it before anything is written."""
    run_dir = Path(config.run_dir)
    recorded_path = run_dir / "adapt_config.json"
    wanted = json.loads(json.dumps(config.to_dict()))
    if recorded_path.is_file():
        try:
            recorded = json.loads(recorded_path.read_text())
        except (ValueError, OSError) as exc:
            raise ConfigError(f"{recorded_path} cannot be read ({type(exc).__name__}): the folder's run is unknown; "
                              "pass a new --run-dir") from None
        differences = _differences(recorded, wanted) if isinstance(recorded, dict) else ["adapt_config.json is not an object"]
        if differences:
            shown = "; ".join(differences[:5]) + (f"; and {len(differences) - 5} more" if len(differences) > 5 else "")
            raise ConfigError(f"{run_dir} belongs to another run ({shown}): resume it with its own settings "
                              "or pass a new --run-dir")
    elif (run_dir / "iterations").is_dir() and any((run_dir / "iterations").iterdir()):
        raise ConfigError(f"{run_dir} holds checkpoints but no adapt_config.json, so what they belong to is unknown: "
                          "pass a new --run-dir")
    from flows.adapt import newest_intact_checkpoint

    found = newest_intact_checkpoint(run_dir)
    if found is not None and found[1].iteration > config.iterations:
        raise ConfigError(f"{run_dir} already holds {found[1].iteration} iterations: pass iterations >= "
                          f"{found[1].iteration} to continue it, or a new run_dir for a shorter run")


def _differences(recorded: dict, wanted: dict, prefix: str = "") -> list[str]:
    out = []
    for key in sorted(set(recorded) | set(wanted)):
        if not prefix and key in RESUMABLE:
            continue
        old, new = recorded.get(key, "<unset>"), wanted.get(key, "<unset>")
        if isinstance(old, dict) and isinstance(new, dict):
            out += _differences(old, new, f"{prefix}{key}.")
        elif old != new:
            out.append(f"{prefix}{key} {json.dumps(old)[:60]} there, {json.dumps(new)[:60]} now")
    return out


def prepare_run_dir(config) -> Path:
    """Check the run folder (``check_run_dir``), then create it and record the run's settings."""
    check_run_dir(config)
    run_dir = Path(config.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_durably(run_dir / "adapt_config.json", json.dumps(config.to_dict(), indent=2))
    return run_dir


def write_durably(path: Path, text: str) -> None:
    """``text`` into ``path`` via a temporary file, fsynced and renamed: complete or absent."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)
