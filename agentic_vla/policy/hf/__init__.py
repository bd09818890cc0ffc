"""A Hugging Face transformers policy with LoRA adapters (type ``hf_vla``), and its registration.

The registry gets a stand-in class so that importing ``agentic_vla.policy`` does not import
transformers and peft (seconds); they load when an ``hf_vla`` policy is built or loaded.
"""

from __future__ import annotations

from agentic_vla.policy.hf.configuration_hf_vla import HFVLAConfig


def policy_class() -> type:
    from agentic_vla.policy.hf.modeling_hf_vla import HFVLAPolicy

    return HFVLAPolicy


class LazyHFVLAPolicy:
    """Registry entry for ``hf_vla``: builds and loads the real ``HFVLAPolicy``."""

    def __new__(cls, config: HFVLAConfig):
        return policy_class()(config)

    @classmethod
    def load(cls, directory):
        return policy_class().load(directory)


__all__ = ["HFVLAConfig", "LazyHFVLAPolicy", "policy_class"]
