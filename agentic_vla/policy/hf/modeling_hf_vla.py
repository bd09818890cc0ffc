"""``HFVLAPolicy``: a transformers vision-language model with peft LoRA adapters behind ``VLAPolicy``.

The action scheme is OpenVLA's: each of the ``action_dim`` dimensions of an action is one of
``n_action_bins`` tokens, the top ``n_action_bins`` ids of the language model's vocabulary
(bin b is id ``action_vocab_end - 1 - b``). Probabilities are taken over those logits only, so a
token's log-probability is over action bins, never over words. Bins decode to OpenVLA's bin
centres in [-1, 1] and are un-normalised with the checkpoint's q01/q99 statistics.

Decoding: ``autoregressive`` generates the chunk's ``chunk_size * action_dim`` tokens one by one
(with the KV cache) and ``log_prob`` recomputes them in one teacher-forced pass; ``parallel``
reads every token from one pass over placeholder tokens (OFT-style). As in TinyVLA, ``act``
samples by Gumbel-max with ``uniform_noise`` (one generator per sample) and records the
log-probabilities under softmax(logits / T).

Only the adapters are trained, saved and stored: ``state_dict`` holds the LoRA tensors (named
with the base's fingerprint, so the Experience Memory never mixes adapters of different bases) and
a checkpoint is ``config.json`` (with the base's path and fingerprint) plus ``adapter.safetensors``.
Outputs of ``act``/``log_prob``/``entropy``/``forward`` are on the CPU, as the flows' tensors are;
gradients flow back to the model's device.
"""

from __future__ import annotations

import inspect
import json
import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from agentic_vla.errors import ConfigError
from agentic_vla.policy.batch import PolicyInput
from agentic_vla.policy.hf.configuration_hf_vla import HFVLAConfig
from agentic_vla.policy.protocol import ActOutput, uniform_noise

CONFIG_FILE = "config.json"
ADAPTER_FILE = "adapter.safetensors"
PEFT_CONFIG_FILE = "adapter_config.json"
log = logging.getLogger(__name__)
_FINGERPRINTS: dict[tuple, str] = {}


class OpenVLAActionTokenizer:
    """Environment actions <-> bin ids, as OpenVLA's ``ActionTokenizer`` and ``predict_action`` do.

    encode: normalise to [-1, 1] with q01/q99 (dimensions where ``mask`` is False pass through,
    OpenVLA's gripper), clip, ``digitize`` against linspace(-1, 1, n_bins): bin = digitize - 1.
    decode: the centre of bin min(b, n_bins - 2) (there are n_bins - 1 centres), then un-normalise.
    """

    def __init__(self, n_bins: int, q01: Sequence[float], q99: Sequence[float], mask: Sequence[bool] | None = None):
        self.n_bins = n_bins
        self.bins = torch.linspace(-1.0, 1.0, n_bins)
        self.centers = (self.bins[:-1] + self.bins[1:]) / 2
        self.q01 = torch.tensor(q01, dtype=torch.float32)
        self.q99 = torch.tensor(q99, dtype=torch.float32)
        self.mask = torch.tensor(mask if mask is not None else [True] * len(q01), dtype=torch.bool)
        if bool((self.q99 <= self.q01)[self.mask].any()):
            raise ConfigError(f"norm_stats need q99 > q01 on every normalised dimension, got {q01} and {q99}")

    def encode(self, actions) -> torch.Tensor:
        a = torch.as_tensor(np.asarray(actions), dtype=torch.float32)
        normalised = torch.where(self.mask, 2 * (a - self.q01) / (self.q99 - self.q01) - 1, a).clamp(-1.0, 1.0)
        return (torch.bucketize(normalised, self.bins, right=True) - 1).clamp(0, self.n_bins - 1)

    def decode(self, tokens) -> torch.Tensor:
        tokens = torch.as_tensor(tokens)
        if tokens.dtype.is_floating_point:
            raise TypeError("OpenVLAActionTokenizer.decode takes integer bin ids")
        normalised = self.centers[tokens.long().cpu().clamp(0, self.n_bins - 2)]
        return torch.where(self.mask, 0.5 * (normalised + 1) * (self.q99 - self.q01) + self.q01, normalised)


def base_fingerprint(path: str | Path) -> str:
    """xxh3-128 over the names and bytes of the base folder's top-level files (config, weights,
    tokenizer, processor, code): the base's identity. Memoised per (name, size, mtime)."""
    import xxhash

    path = Path(path)
    files = sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
    key = (str(path.resolve()), tuple((p.name, p.stat().st_size, p.stat().st_mtime_ns) for p in files))
    if key not in _FINGERPRINTS:
        digest = xxhash.xxh3_128()
        for p in files:
            digest.update(p.name.encode() + b"\0")
            with open(p, "rb") as handle:
                while chunk := handle.read(1 << 24):
                    digest.update(chunk)
        _FINGERPRINTS[key] = digest.hexdigest()
    return _FINGERPRINTS[key]


def resolve_device_dtype(config: HFVLAConfig) -> tuple[torch.device, torch.dtype]:
    device = torch.device("cuda" if config.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if config.device == "auto" else config.device))
    if config.dtype == "auto":
        return device, torch.bfloat16 if device.type == "cuda" else torch.float32
    return device, getattr(torch, config.dtype)


def base_folder(config: HFVLAConfig) -> Path:
    path = Path(config.base_path)
    if not config.base_path or not (path / "config.json").is_file():
        raise ConfigError(f"HFVLAConfig.base_path={config.base_path!r} is not a local model folder with a config.json "
                          "(hub names are not fetched: download the checkpoint first, docs/policies.md)")
    return path


def load_base(config: HFVLAConfig, dtype: torch.dtype):
    """(model, processor) from ``config.base_path`` with ``local_files_only=True``."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    path = base_folder(config)
    auto_map = json.loads((path / "config.json").read_text()).get("auto_map", {})
    if config.backbone == "openvla":
        from transformers.dynamic_module_utils import get_class_from_dynamic_module

        reference = auto_map.get("AutoModelForVision2Seq") or auto_map.get("AutoModelForImageTextToText")
        if not reference:
            raise ConfigError(f"{path}/config.json has no auto_map entry for AutoModelForVision2Seq: not an OpenVLA folder")
        model_cls = get_class_from_dynamic_module(reference, str(path), local_files_only=True)
        model = model_cls.from_pretrained(str(path), dtype=dtype, local_files_only=True, trust_remote_code=True)
    else:
        model = AutoModelForImageTextToText.from_pretrained(str(path), dtype=dtype, local_files_only=True,
                                                            trust_remote_code=config.trust_remote_code)
    processor = AutoProcessor.from_pretrained(str(path), local_files_only=True,
                                              trust_remote_code=config.trust_remote_code)
    return model, processor


def _norm_stats(config: HFVLAConfig) -> dict:
    if config.norm_stats is not None:
        return config.norm_stats
    stats = json.loads((Path(config.base_path) / "config.json").read_text()).get("norm_stats")
    if stats:
        key = config.unnorm_key
        if key is None:
            if len(stats) != 1:
                raise ConfigError(f"the base holds norm_stats for {sorted(stats)}: set HFVLAConfig.unnorm_key to one")
            key = next(iter(stats))
        if key not in stats:
            raise ConfigError(f"HFVLAConfig.unnorm_key={key!r} is not among the base's norm_stats {sorted(stats)}")
        action = stats[key]["action"]
        return {"q01": list(action["q01"]), "q99": list(action["q99"]),
                "mask": list(action.get("mask", [True] * config.action_dim))}
    return {"q01": [-1.0] * config.action_dim, "q99": [1.0] * config.action_dim, "mask": [True] * config.action_dim}


class HFVLAPolicy(nn.Module):
    def __init__(self, config: HFVLAConfig):
        super().__init__()
        from peft import LoraConfig, get_peft_model

        self.config = config
        fingerprint = base_fingerprint(base_folder(config))  # checked before the (large) weights load
        if config.base_fingerprint and fingerprint != config.base_fingerprint:
            raise ConfigError(f"the base at {config.base_path} has fingerprint {fingerprint[:16]}, but these adapters were "
                              f"trained on {config.base_fingerprint[:16]}: point base_path at the original base")
        self.device, self.dtype = resolve_device_dtype(config)
        base, self.processor = load_base(config, self.dtype)
        config.base_fingerprint = fingerprint
        base.requires_grad_(False)
        lora = LoraConfig(r=config.lora_rank, lora_alpha=config.lora_alpha, lora_dropout=config.lora_dropout,
                          target_modules=config.target_modules, bias="none",
                          init_lora_weights=True if config.lora_init == "default" else config.lora_init)
        self.model = get_peft_model(base, lora).to(self.device)
        text_tokenizer = getattr(self.processor, "tokenizer", self.processor)
        text_tokenizer.padding_side = "left"  # every prompt ends in the same column
        self.vocab_end = config.action_vocab_end or len(text_tokenizer)
        n_logits = self.model.get_output_embeddings().weight.shape[0]
        if not config.n_action_bins <= self.vocab_end <= n_logits:
            raise ConfigError(f"action_vocab_end={self.vocab_end} must lie in [n_action_bins={config.n_action_bins}, "
                              f"{n_logits}] (the model's output size)")
        self.placeholder_id = (config.parallel_placeholder_id if config.parallel_placeholder_id is not None
                               else text_tokenizer.pad_token_id)
        if config.decoding == "parallel" and self.placeholder_id is None:
            raise ConfigError("decoding='parallel' needs a placeholder token: set parallel_placeholder_id "
                              "(the tokenizer has no pad token)")
        config.norm_stats = _norm_stats(config)
        self.tokenizer = OpenVLAActionTokenizer(config.n_action_bins, config.norm_stats["q01"],
                                                config.norm_stats["q99"], config.norm_stats.get("mask"))
        self._prefix = f"adapter@{fingerprint[:16]}."
        self._trainable = [name for name, p in self.model.named_parameters() if p.requires_grad]
        forward = inspect.signature(self.model.get_base_model().forward).parameters
        self._cache_kw = "cache" if "cache" in forward else "past_key_values"
        self._positions = "position_ids" in forward
        self._keep = "logits_to_keep" in forward
        self.last_warm_start_truncation: dict | None = None
        self.eval()

    # ------------------------------------------------------------------ properties
    @property
    def teacher_forced(self) -> bool:
        """Whether ``forward`` needs the target tokens (autoregressive decoding): ``bc_loss`` asks."""
        return self.config.decoding == "autoregressive"

    @property
    def follows_suggestions(self) -> bool:
        return bool(self.config.trained_with_suggestions)

    @property
    def n_tokens(self) -> int:
        return self.config.chunk_size * self.config.action_dim

    # ------------------------------------------------------------------ inputs
    def prompts(self, batch: PolicyInput) -> list[str]:
        """OpenVLA's prompt per sample, the LGE suggestion appended to the instruction."""
        c = self.config
        image_token = getattr(self.processor, "image_token", None)
        texts = []
        for instruction, suggestion in zip(batch.instructions, batch.suggestions):
            text = instruction.strip().rstrip(".").lower()
            if suggestion:
                text = f"{text}{c.suggestion_joiner}{suggestion.strip().rstrip('.').lower()}"
            prompt = c.prompt.format(instruction=text)
            if image_token and image_token not in prompt:  # native VLM processors expand this placeholder
                prompt = image_token + prompt
            texts.append(prompt)
        return texts

    def encode(self, batch: PolicyInput) -> dict[str, torch.Tensor]:
        """The processor's model inputs (left-padded) on the model's device."""
        from PIL import Image

        c = self.config
        if c.image_key not in batch.images:
            raise ConfigError(f"HFVLAPolicy reads camera {c.image_key!r} but the batch has {sorted(batch.images)}: run the "
                              "environment in camera mode (obs_mode='camera'), or set HFVLAConfig.image_key")
        images = batch.images[c.image_key].cpu().numpy()
        if c.rotate_image_180:
            images = images[:, ::-1, ::-1]
        pil = [Image.fromarray(np.ascontiguousarray(image)) for image in images]
        encoded = dict(self.processor(text=self.prompts(batch), images=pil, return_tensors="pt", padding=True))
        ids, mask = encoded["input_ids"], encoded["attention_mask"]
        suffix = c.prompt_suffix_token_id
        if suffix is not None and not bool((ids[:, -1] == suffix).all()):
            ids = torch.cat([ids, torch.full((len(ids), 1), suffix, dtype=ids.dtype)], dim=1)
            mask = torch.cat([mask, torch.ones(len(ids), 1, dtype=mask.dtype)], dim=1)
        encoded["input_ids"], encoded["attention_mask"] = ids, mask
        out = {}
        for key, value in encoded.items():
            if isinstance(value, torch.Tensor):
                value = value.to(self.device)
                if value.is_floating_point():
                    value = value.to(self.dtype)
            out[key] = value
        return out

    def _bins_to_ids(self, bins: torch.Tensor) -> torch.Tensor:
        return self.vocab_end - 1 - bins.long()

    def _bin_logits(self, logits: torch.Tensor) -> torch.Tensor:
        """(..., vocab) -> (..., n_bins) float32, index b = token ``vocab_end - 1 - b``."""
        return logits[..., self.vocab_end - self.config.n_action_bins : self.vocab_end].float().flip(-1)

    def _run(self, inputs: dict, extra_ids: torch.Tensor | None, keep: int, cache=None, use_cache: bool = False):
        """One forward pass over the prompt (or the cache) plus ``extra_ids``; logits of the last ``keep`` positions."""
        ids, mask = inputs["input_ids"], inputs["attention_mask"]
        if extra_ids is not None:
            ids = torch.cat([ids, extra_ids.to(ids.dtype)], dim=1)
            mask = torch.cat([mask, torch.ones_like(extra_ids, dtype=mask.dtype)], dim=1)
        kwargs = {k: v for k, v in inputs.items() if k not in ("input_ids", "attention_mask")}
        if self._positions:  # left padding: positions count real tokens, so a row ignores its neighbours' lengths
            kwargs["position_ids"] = (mask.long().cumsum(-1) - 1).clamp(min=0)
        if self._keep:
            kwargs["logits_to_keep"] = keep
        out = self.model(input_ids=ids, attention_mask=mask, use_cache=use_cache, **kwargs)
        return out.logits[:, -keep:], mask, getattr(out, self._cache_kw, None)

    def _step(self, ids: torch.Tensor, mask: torch.Tensor, cache):
        kwargs = {self._cache_kw: cache}
        if self._positions:
            kwargs["position_ids"] = mask.long().sum(-1, keepdim=True) - 1
        out = self.model(input_ids=ids, attention_mask=mask, use_cache=True, **kwargs)
        return out.logits[:, -1], getattr(out, self._cache_kw, None)

    # ------------------------------------------------------------------ outputs
    def forward(self, batch: PolicyInput, tokens: torch.Tensor | None = None) -> torch.Tensor:
        """Action-bin logits (B, chunk_size, action_dim, n_bins), float32 on the CPU. Autoregressive
        decoding needs ``tokens`` (B, H, A), the bins to condition on (teacher forcing)."""
        c, n = self.config, self.n_tokens
        inputs = self.encode(batch)
        B = len(batch)
        if c.decoding == "parallel":
            placeholders = torch.full((B, n), self.placeholder_id, dtype=torch.long, device=self.device)
            logits, _, _ = self._run(inputs, placeholders, n)
        else:
            if tokens is None:
                raise ValueError("autoregressive decoding: forward needs the tokens to condition on (teacher forcing)")
            previous = self._bins_to_ids(tokens.reshape(B, n)[:, :-1].to(self.device))
            logits, _, _ = self._run(inputs, previous, n)
        return self._bin_logits(logits).view(B, c.chunk_size, c.action_dim, c.n_action_bins).cpu()

    def token_log_probs(self, batch: PolicyInput, temperature: float = 1.0,
                        tokens: torch.Tensor | None = None) -> torch.Tensor:
        """log softmax(logits / temperature) over the bins: (B, H, action_dim, n_bins)."""
        if not temperature > 0:
            raise ValueError(f"temperature must be positive (use greedy=True for argmax), got {temperature}")
        return torch.log_softmax(self(batch, tokens) / temperature, dim=-1)

    def _sample(self, log_probs: torch.Tensor, greedy: bool, generator) -> torch.Tensor:
        if greedy:
            return log_probs.argmax(dim=-1)
        uniform = uniform_noise(log_probs.shape, generator, log_probs.device)
        gumbel = -torch.log(-torch.log(uniform.clamp_(min=torch.finfo(uniform.dtype).tiny)))
        return (log_probs + gumbel).argmax(dim=-1)

    @torch.no_grad()
    def _generate(self, batch: PolicyInput, temperature: float, greedy: bool, generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Autoregressive decoding with the KV cache: (bins (B, n), per-step log-probs (B, n, n_bins))."""
        if not temperature > 0:
            raise ValueError(f"temperature must be positive (use greedy=True for argmax), got {temperature}")
        inputs = self.encode(batch)
        logits, mask, cache = self._run(inputs, None, 1, use_cache=True)
        logits = logits[:, -1]
        bins, steps = [], []
        for i in range(self.n_tokens):
            log_probs = torch.log_softmax(self._bin_logits(logits).cpu() / temperature, dim=-1)
            chosen = self._sample(log_probs, greedy, generator)
            bins.append(chosen)
            steps.append(log_probs)
            if i + 1 < self.n_tokens:
                mask = torch.cat([mask, torch.ones(len(mask), 1, dtype=mask.dtype, device=mask.device)], dim=1)
                logits, cache = self._step(self._bins_to_ids(chosen).unsqueeze(1).to(self.device), mask, cache)
        return torch.stack(bins, dim=1), torch.stack(steps, dim=1)

    @torch.no_grad()
    def act(self, batch: PolicyInput, temperature: float = 1.0, greedy: bool = False,
            generator: torch.Generator | Sequence[torch.Generator] | None = None) -> ActOutput:
        """Sample a chunk per sample; log-probs under softmax(logits / temperature), greedy or not.
        ``generator``: one for the batch, or one per sample (draws then ignore batch neighbours)."""
        c = self.config
        shape = (len(batch), c.chunk_size, c.action_dim)
        if c.decoding == "parallel":
            log_probs = self.token_log_probs(batch, temperature)
            tokens = self._sample(log_probs, greedy, generator)
        else:
            flat, steps = self._generate(batch, temperature, greedy, generator)
            tokens, log_probs = flat.view(shape), steps.view(*shape, c.n_action_bins)
        return ActOutput(actions=self.tokenizer.decode(tokens), tokens=tokens,
                         log_probs=log_probs.gather(-1, tokens.unsqueeze(-1)).squeeze(-1))

    def log_prob(self, batch: PolicyInput, tokens: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
        """Differentiable (B, H, action_dim) log-probabilities of ``tokens`` (one teacher-forced pass)."""
        tokens = tokens.long().cpu()
        log_probs = self.token_log_probs(batch, temperature, tokens)
        return log_probs.gather(-1, tokens.unsqueeze(-1)).squeeze(-1)

    @torch.no_grad()
    def entropy(self, batch: PolicyInput, temperature: float = 1.0) -> torch.Tensor:
        """(B, H, action_dim) entropies; autoregressive: of each token's distribution along the greedy chunk."""
        c = self.config
        if c.decoding == "parallel":
            log_probs = self.token_log_probs(batch, temperature)
        else:
            log_probs = self._generate(batch, temperature, True, None)[1].view(len(batch), c.chunk_size, c.action_dim, -1)
        return -(log_probs.exp() * log_probs).sum(dim=-1)

    # ------------------------------------------------------------------ adapters only
    def state_dict(self, *args, **kwargs) -> dict[str, torch.Tensor]:
        """The LoRA tensors only, named ``adapter@<base fingerprint>.<peft name>``: the frozen base
        is never copied into a checkpoint or the Experience Memory."""
        params = dict(self.model.named_parameters())
        return {self._prefix + name: params[name].detach() for name in self._trainable}

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Copy adapters in. Adapters of a higher rank (the exact warm start of k entries, rank k r)
        are truncated to ``lora_rank`` by SVD (``warm_start_rank='truncate'``); the errors are kept
        in ``last_warm_start_truncation``."""
        from torch.nn.modules.module import _IncompatibleKeys

        from memory_store.adapters import truncate_adapters

        expected = {self._prefix + name for name in self._trainable}
        missing = sorted(expected - set(state_dict))
        unexpected = sorted(set(state_dict) - expected)
        if strict and (missing or unexpected):
            raise RuntimeError(f"adapters do not fit this policy (base {self._prefix[8:-1]}): missing {missing[:3]}, "
                               f"unexpected {unexpected[:3]} ({len(missing)} and {len(unexpected)} in all)")
        state = {k: v for k, v in state_dict.items() if k in expected}
        params = dict(self.model.named_parameters())
        too_high = [k for k, v in state.items() if "lora_A" in k and v.shape[0] > params[k[len(self._prefix):]].shape[0]]
        self.last_warm_start_truncation = None
        if too_high:
            if self.config.warm_start_rank == "reject":
                raise RuntimeError(f"adapters of rank {state[too_high[0]].shape[0]} for a rank-{self.config.lora_rank} policy")
            state, errors = truncate_adapters(state, self.config.lora_rank)
            values = list(errors.values())
            self.last_warm_start_truncation = {"layers": len(values), "max_relative_error": max(values),
                                               "mean_relative_error": sum(values) / len(values)}
            log.info("warm start: adapters truncated to rank %d by SVD, relative error max %.3g mean %.3g",
                     self.config.lora_rank, max(values), sum(values) / len(values))
        with torch.no_grad():
            for key, value in state.items():
                target = params[key[len(self._prefix):]]
                if target.shape != value.shape:
                    raise RuntimeError(f"adapter {key}: shape {tuple(value.shape)} != {tuple(target.shape)}")
                target.copy_(value.to(target.device, target.dtype))
        return _IncompatibleKeys(missing, unexpected)

    # ------------------------------------------------------------------ persistence
    def save(self, directory: str | Path) -> None:
        """``config.json`` (with the base's path and fingerprint), ``adapter.safetensors`` and peft's
        ``adapter_config.json``; never the base's weights."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        (directory / CONFIG_FILE).write_text(json.dumps(self.config.to_dict(), indent=2) + "\n")
        tensors = {k: v.cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(tensors, directory / ADAPTER_FILE, metadata={"format": "pt", "policy_type": self.config.type,
                                                               "base_fingerprint": self.config.base_fingerprint})
        peft_config = self.model.peft_config["default"].to_dict()
        peft_config = {k: (sorted(v) if isinstance(v, set) else v) for k, v in peft_config.items()}
        (directory / PEFT_CONFIG_FILE).write_text(json.dumps(peft_config, indent=2, default=str) + "\n")

    @classmethod
    def load(cls, directory: str | Path) -> "HFVLAPolicy":
        """The policy saved in ``directory``: its base loaded from the recorded path (fingerprint
        checked), the adapters applied; in eval mode."""
        directory = Path(directory)
        for name in (CONFIG_FILE, ADAPTER_FILE):
            if not (directory / name).is_file():
                raise ConfigError(f"No HFVLA checkpoint in {directory}: {name} is missing")
        config = HFVLAConfig.from_dict(json.loads((directory / CONFIG_FILE).read_text()))
        policy = cls(config)
        policy.load_state_dict(load_file(directory / ADAPTER_FILE))
        return policy.eval()
