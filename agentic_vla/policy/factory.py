"""Build or load a policy from its config's ``type``, so flows never name a policy class."""

from __future__ import annotations

import json
from pathlib import Path

from agentic_vla.errors import ConfigError
from agentic_vla.policy.configuration_tiny_vla import TinyVLAConfig
from agentic_vla.policy.modeling_tiny_vla import CONFIG_FILE, TinyVLAPolicy

# type -> (config class, policy class)
_POLICIES: dict[str, tuple[type, type]] = {}


def register_policy(config_cls: type, policy_cls: type) -> None:
    _POLICIES[config_cls.type] = (config_cls, policy_cls)


register_policy(TinyVLAConfig, TinyVLAPolicy)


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
    kind = json.loads(config_path.read_text()).get("type", TinyVLAConfig.type)
    return _lookup(kind)[1].load(directory)
