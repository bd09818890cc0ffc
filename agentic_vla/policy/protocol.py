"""The contract between the flows (SFT, evaluation, GRPO, language-guided exploration) and a policy.

Flows only ever see a ``VLAPolicy``: they build a ``PolicyInput`` with ``collate``, call ``act``
during rollouts, keep the sampled ``tokens`` and their ``log_probs``, and in the GRPO update call
``log_prob`` on the same batch and tokens to get differentiable log-probabilities under the current
weights. Actions are chunks: ``act`` returns (B, H, action_dim), of which an executor runs the first
``config.n_action_steps`` before asking again.

How a larger VLA (e.g. OpenVLA-OFT on a GPU) plugs in, without touching the flows:

1. Write ``MyVLAConfig``, a dataclass with a class attribute ``type = "my_vla"``, the fields
   ``chunk_size``, ``n_action_steps``, ``action_dim`` and ``n_action_bins``, plus ``to_dict()`` and
   ``from_dict()`` (a JSON round trip).
2. Write ``MyVLAPolicy(torch.nn.Module)`` with the methods below. It receives the raw
   ``PolicyInput``: instruction and suggestion strings (build the prompt, e.g.
   ``"In: What action should the robot take to {instruction}? {suggestion}\\nOut:"``, and run the
   model's own tokenizer), the object-centric state, and uint8 camera images (resize and normalise
   them as the vision backbone expects; collate keeps every key in ``image_keys``). Map the
   model's action-token logits to shape (B, H, action_dim, n_bins) and everything else follows:
   ``act`` samples from ``softmax(logits / temperature)`` (argmax when greedy; draw the noise with
   ``uniform_noise``, which takes the rollout engine's one generator per sample) and ``log_prob``
   gathers ``log_softmax(logits / temperature)`` at the given tokens. For OpenVLA the 256 action
   bins are the last 256 entries of the Llama vocabulary: slice those logits before the softmax so
   that log-probabilities are over the action bins only (what SimpleVLA-RL does).
3. ``save(directory)`` writes ``config.json`` (``config.to_dict()``, which includes ``"type"``) and
   safetensors weights (for a fine-tuned 7B model, LoRA adapters only); ``load(directory)`` is a
   classmethod that reads them back.
4. ``agentic_vla.policy.register_policy(MyVLAConfig, MyVLAPolicy)``; ``load_policy(directory)`` and
   ``make_policy(config)`` then dispatch on ``config.type``.
5. Optionally, say whether the model was trained to act on language suggestions: a
   ``follows_suggestions`` property on the policy, or a ``trained_with_suggestions`` config field
   saved in ``config.json`` (TinyVLA's, set by ``train_supervised``). Language-Guided Exploration
   reads it through ``follows_suggestions(policy)``; a backend that says nothing counts as not
   trained, and the adapt flow then runs without LGE unless ``ExplorationConfig.untrained_base="allow"``.
6. Optionally, a ``weights_interface()`` method: a key for what the weights mean beyond their
   shapes (normalisation statistics, input scales), None at the defaults. The Experience Memory
   mixes only entries whose key equals the requesting policy's (``weights_interface(policy)``).

Rollouts and GRPO updates should run with ``policy.eval()``: dropout would make the log-probs
recorded at rollout time disagree with those recomputed in the update, and the PPO ratio noisy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Protocol, Sequence, runtime_checkable

import torch

from agentic_vla.policy.batch import PolicyInput


@dataclass
class ActOutput:
    actions: torch.Tensor  # (B, H, action_dim) float32, decoded bin centres in [low, high]
    tokens: torch.Tensor  # (B, H, action_dim) long, the sampled bin ids
    log_probs: torch.Tensor  # (B, H, action_dim) float32, log p(token) under softmax(logits / T)


@runtime_checkable
class VLAPolicy(Protocol):
    config: Any

    def act(
        self,
        batch: PolicyInput,
        temperature: float = 1.0,
        greedy: bool = False,
        generator: torch.Generator | Sequence[torch.Generator] | None = None,
    ) -> ActOutput:
        """Sample one action chunk per sample (no gradient). ``generator``: one for the batch, or one
        per sample (the rollout engine's, so that a sample's draws ignore its batch neighbours)."""

    def log_prob(self, batch: PolicyInput, tokens: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
        """Differentiable (B, H, action_dim) log-probabilities of ``tokens`` under softmax(logits / T)."""

    def entropy(self, batch: PolicyInput, temperature: float = 1.0) -> torch.Tensor:
        """(B, H, action_dim) entropy of each token's temperature-scaled distribution."""

    def parameters(self) -> Iterator[torch.nn.Parameter]: ...

    def train(self, mode: bool = True) -> Any: ...

    def eval(self) -> Any: ...

    def state_dict(self) -> dict[str, torch.Tensor]: ...

    def load_state_dict(self, state_dict: dict[str, torch.Tensor], strict: bool = True) -> Any: ...

    def save(self, directory: str | Path) -> None: ...

    @classmethod
    def load(cls, directory: str | Path) -> "VLAPolicy": ...


def follows_suggestions(policy: Any) -> bool:
    """Whether ``policy`` was trained to act on LGE's suggestions: its own ``follows_suggestions``
    where it has one (a backend answers for itself), else its config's ``trained_with_suggestions``,
    else False (an unknown backend is not assumed to have learnt an input it may never have seen)."""
    answer = getattr(policy, "follows_suggestions", None)
    if answer is None:
        answer = getattr(getattr(policy, "config", None), "trained_with_suggestions", False)
    return bool(answer)


# The Experience Memory tag that holds ``weights_interface(policy)`` (tasks.memorize, tasks.retrieve).
INTERFACE_TAG = "policy_interface"


def weights_interface(policy: Any) -> str | None:
    """What a policy's weights mean beyond their shapes, as a short key: two policies of one
    architecture whose keys differ (e.g. action bins fitted to other demos) must not be mixed by
    the Experience Memory. The policy's own ``weights_interface()`` where it has one; None (the
    default interface, which every entry stored without the tag has) otherwise."""
    method = getattr(policy, "weights_interface", None)
    return method() if callable(method) else None


def reconfigure(policy: Any, **changes: Any) -> Any:
    """``policy`` with its config's fields ``changes`` set through the config's own checks (a
    dataclass ``replace`` runs ``__post_init__`` again), e.g. ``n_action_steps``; a field the
    config lacks or a value it refuses is a ConfigError naming it, and the policy is left as it was."""
    from agentic_vla.errors import ConfigError

    config = policy.config
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(changes) - fields)
    if unknown:
        raise ConfigError(f"{type(config).__name__} has no field {', '.join(unknown)}: this backend cannot run "
                          f"with {', '.join(f'{k}={changes[k]!r}' for k in unknown)}")
    policy.config = dataclasses.replace(config, **changes)
    return policy


def uniform_noise(shape: torch.Size | tuple[int, ...], generator: torch.Generator | Sequence[torch.Generator] | None,
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """U(0, 1) noise of ``shape`` (B, ...): from one generator, or row b from ``generator[b]``.

    With one generator per row, row b's values are the same whatever the other rows are, which
    is what makes an episode's sampled actions independent of the batch it happened to share.
    """
    if generator is None or isinstance(generator, torch.Generator):
        return torch.rand(shape, generator=generator, device=device)
    if len(generator) != shape[0]:
        raise ValueError(f"{len(generator)} generators for a batch of {shape[0]}: pass one per sample")
    return torch.stack([torch.rand(tuple(shape[1:]), generator=g) for g in generator]).to(device)
