"""Policies: the ``VLAPolicy`` contract the flows use and the embedded default, ``TinyVLAPolicy``.

See ``agentic_vla.policy.protocol`` for how a larger VLA (OpenVLA-OFT) plugs in, and
``agentic_vla.policy.hf`` (type ``hf_vla``, docs/policies.md) for the Hugging Face backend with LoRA.
"""

from agentic_vla.policy.batch import PolicyInput, collate
from agentic_vla.policy.configuration_tiny_vla import TinyVLAConfig
from agentic_vla.policy.hf import HFVLAConfig
from agentic_vla.policy.factory import load_policy, make_policy, register_policy
from agentic_vla.policy.modeling_tiny_vla import TinyVLAPolicy
from agentic_vla.policy.protocol import ActOutput, VLAPolicy
from agentic_vla.policy.tokenizer import ActionTokenizer

__all__ = [
    "ActOutput",
    "ActionTokenizer",
    "HFVLAConfig",
    "PolicyInput",
    "TinyVLAConfig",
    "TinyVLAPolicy",
    "VLAPolicy",
    "collate",
    "load_policy",
    "make_policy",
    "register_policy",
]
