"""Decomposers: instruction -> sub-goals, the first stage of Adaptive Reward Synthesis.

Backends behind one ``Decomposer`` protocol, chosen by ``DecomposerConfig.backend``:

- ``rule``: the embedded grammar of manipulation instructions (rule_based.py), the default;
- ``llm``: a language model on an OpenAI-compatible server (vLLM, Ollama, llama.cpp), falling back to
  ``rule`` when it fails unless ``fallback=False``;
- ``none`` and ``fixed3``: the paper's baselines (no decomposition, fixed 3-step).
"""

from __future__ import annotations

from dataclasses import dataclass

from agentic_vla.clients import ChatClient, ChatClientConfig
from agentic_vla.decomposers.baselines import FixedThreeStep, NoDecomposition
from agentic_vla.decomposers.llm import LLMDecomposer
from agentic_vla.decomposers.protocol import Decomposer
from agentic_vla.decomposers.rule_based import RuleBasedDecomposer, parse_instruction
from agentic_vla.errors import ConfigError

BACKENDS = ("rule", "llm", "none", "fixed3")


@dataclass(frozen=True)
class DecomposerConfig:
    backend: str = "rule"  # which decomposer (BACKENDS; the module docstring says what each is)
    # llm only from here on (agentic_vla.clients.ChatClientConfig says more on each)

    url: str = "http://127.0.0.1:8000/v1"  # OpenAI-compatible base URL (backend llm)
    model: str = ""  # model name as the LLM server knows it
    timeout_s: float = 30.0
    max_retries: int = 1
    api_key_env: str = ""  # the NAME of the variable holding the key, never the key
    # The prompt asks for 2-6 (the paper's range); a little more is still a plan for a two-object
    # task, a much longer list is a model rambling, and is rejected.
    max_subgoals: int = 8
    fallback: bool = True  # on a failing server, use the rule-based parser (warned) rather than raise

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ConfigError(f"unknown decomposer backend {self.backend!r}; choose one of {', '.join(BACKENDS)}")
        if self.max_subgoals < 1:
            raise ConfigError(f"max_subgoals must be at least 1, got {self.max_subgoals}")
        if self.backend == "llm":
            self.client_config()  # validates url, model, timeout, retries, api_key_env

    def client_config(self) -> ChatClientConfig:
        return ChatClientConfig(base_url=self.url, model=self.model, timeout_s=self.timeout_s,
                                max_retries=self.max_retries, api_key_env=self.api_key_env)


def make_decomposer(config: DecomposerConfig | None = None) -> Decomposer:
    config = config or DecomposerConfig()
    if config.backend == "llm":
        fallback = RuleBasedDecomposer() if config.fallback else None
        return LLMDecomposer(ChatClient(config.client_config()), config.max_subgoals, fallback)
    return {"rule": RuleBasedDecomposer, "none": NoDecomposition, "fixed3": FixedThreeStep}[config.backend]()


__all__ = ["BACKENDS", "Decomposer", "DecomposerConfig", "FixedThreeStep", "LLMDecomposer", "NoDecomposition",
           "RuleBasedDecomposer", "make_decomposer", "parse_instruction"]
