"""Build or load a policy from its config's ``type``, so flows never name a policy class."""

from __future__ import annotations

import json
from pathlib import Path

from agentic_vla.errors import ConfigError
from agentic_vla.policy.configuration_tiny_vla import TinyVLAConfig
from agentic_vla.policy.hf import HFVLAConfig, LazyHFVLAPolicy
from agentic_vla.policy.modeling_tiny_vla import CONFIG_FILE, TinyVLAPolicy

# type -> (config class, policy class)
_POLICIES: dict[str, tuple[type, type]] = {}


def register_policy(config_cls: type, policy_cls: type) -> None:
    _POLICIES[config_cls.type] = (config_cls, policy_cls)


register_policy(TinyVLAConfig, TinyVLAPolicy)
register_policy(HFVLAConfig, LazyHFVLAPolicy)  # transformers + peft load only when one is built


def _lookup(kind: str) -> tuple[type, type]:
    if kind not in _POLICIES:
        raise ConfigError(f"Unknown policy type {kind!r}; registered types: {sorted(_POLICIES)}")
    return _POLICIES[kind]


def make_policy(config):
    """A freshly initialised policy for ``config`` (a config object, or its ``to_dict()``)."""
    if isinstance(config, dict):
        config = _lookup(config.get("type", TinyVLAConfig.type))[0].from_dict(config)
    return _lookup(config.type)[1](config)


def load_policy(directory: str | Path):
    """The policy saved in ``directory`` by its ``save`` method, whatever its type."""
    config_path = Path(directory) / CONFIG_FILE
    if not config_path.is_file():
        raise ConfigError(f"No policy checkpoint in {directory}: {CONFIG_FILE} is missing")
    try:
        config = json.loads(config_path.read_text())
        kind = config.get("type", TinyVLAConfig.type) if isinstance(config, dict) else None
    except (ValueError, OSError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        raise ConfigError(f"the policy checkpoint's {config_path} is not readable JSON ({_first_line(exc)})") from None
    if not isinstance(kind, str):
        raise ConfigError(f"the policy checkpoint's {config_path} is not a policy config (a JSON object with a type)")
    try:
        return _lookup(kind)[1].load(directory)
    except ConfigError:
        raise
    except Exception as exc:  # weights that do not fit the config, a damaged weights file, a bad field
        raise ConfigError(f"the policy checkpoint in {directory} cannot be loaded: {type(exc).__name__}: "
                          f"{_first_line(exc)} (its {CONFIG_FILE} and weights must come from one save)") from None


def _first_line(exc: BaseException) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    more = f" (and {len(lines) - 1} more lines)" if len(lines) > 1 else ""
    return lines[0][:300] + more
