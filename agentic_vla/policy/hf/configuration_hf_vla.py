"""Configuration of ``HFVLAPolicy``: a Hugging Face transformers vision-language model with LoRA
adapters, acting through OpenVLA's action scheme.

Importing this module does not import transformers or peft, so that registering the type costs
nothing for users of the embedded TinyVLA.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from agentic_vla.config import typed_from_dict
from agentic_vla.errors import ConfigError
from agentic_vla.text_encoder import DEFAULT_TEXT_ENCODER

BACKBONES = ("native", "openvla")
DECODINGS = ("autoregressive", "parallel")
WARM_START_RANKS = ("truncate", "reject")
# OpenVLA's prompt (prismatic's PurePromptBuilder for the v01 Llama-2 checkpoints use the same text).
OPENVLA_PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
# OpenVLA appends Llama-2's empty-string token (id 29871) when the tokenizer did not; see
# OpenVLAForActionPrediction.predict_action.
OPENVLA_EMPTY_TOKEN_ID = 29871


@dataclass
class HFVLAConfig:
    type = "hf_vla"  # class attribute, not a field: the key ``load_policy`` dispatches on

    # --- the base model: a local folder, never a hub name (nothing is fetched at run time)
    base_path: str = ""
    # "native": a transformers vision-language class loaded with AutoModelForImageTextToText
    # (LlavaForConditionalGeneration is the one tested). "openvla": an OpenVLA checkpoint folder,
    # whose modeling code ships in the folder; it needs trust_remote_code=True, set explicitly.
    backbone: str = "native"
    # Runs Python code from base_path. Off unless you trust that folder (docs/policies.md).
    trust_remote_code: bool = False
    # The base's identity: xxh3-128 of its config.json and weight files, set on first build and
    # checked on every load, so adapters are never applied to another base.
    base_fingerprint: str = ""

    # --- actions: OpenVLA's scheme, n_action_bins tokens at the top of the vocabulary
    action_dim: int = 7
    chunk_size: int = 1  # OpenVLA predicts one action; OFT-style chunks use e.g. 8 with decoding="parallel"
    n_action_steps: int = 1
    n_action_bins: int = 256
    # Action token ids are [action_vocab_end - n_action_bins, action_vocab_end), bin b at
    # action_vocab_end - 1 - b. None: the tokenizer's vocabulary size (OpenVLA: 32000, the Llama
    # vocabulary before padding to a multiple of 64).
    action_vocab_end: int | None = None
    # "autoregressive": one token at a time, each conditioned on the tokens before it (OpenVLA).
    # "parallel": the prompt followed by chunk_size * action_dim placeholder tokens in one forward
    # pass, each placeholder's logits giving one action token (OFT-style, but with the base's own
    # causal attention: OFT's bidirectional action attention needs a modified model).
    decoding: str = "autoregressive"
    parallel_placeholder_id: int | None = None  # None: the tokenizer's pad token
    # Dataset statistics to un-normalise actions: {"q01": [...], "q99": [...], "mask": [...]}.
    # None: read from the base's config.json ``norm_stats[unnorm_key]["action"]`` (OpenVLA's), else
    # the identity on [-1, 1] (the environments' action range).
    norm_stats: dict | None = None
    unnorm_key: str | None = None

    # --- inputs
    prompt: str = OPENVLA_PROMPT
    # How an LGE suggestion joins the instruction inside the prompt.
    suggestion_joiner: str = ", "
    image_key: str = "agentview_image"
    use_images: bool = True  # accepted for the camera-mode flows; the model always needs its camera
    rotate_image_180: bool = False  # LIBERO renders upside down; OpenVLA's LIBERO evaluation rotates
    prompt_suffix_token_id: int | None = None  # appended after the prompt's tokens (OpenVLA: 29871)

    # --- LoRA (peft); the base stays frozen. OpenVLA's fine-tuning defaults.
    lora_rank: int = 32
    lora_alpha: float = 16.0
    lora_dropout: float = 0.0
    target_modules: str | list[str] = "all-linear"
    lora_init: str = "gaussian"
    # A warm start may hand back adapters of rank k * lora_rank (the exact mixture of k entries,
    # memory_store.adapters): "truncate" projects them to lora_rank by SVD, "reject" raises.
    warm_start_rank: str = "truncate"

    # --- numerics
    device: str = "auto"  # "auto": CUDA when present, else CPU
    dtype: str = "auto"  # "auto": bfloat16 on CUDA, float32 on CPU

    # --- memory keys and LGE
    text_encoder: str = DEFAULT_TEXT_ENCODER  # embeds instructions for the Experience Memory only
    trained_with_suggestions: bool = False

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"HFVLAConfig.backbone must be one of {list(BACKBONES)}, got {self.backbone!r}")
        if self.decoding not in DECODINGS:
            raise ConfigError(f"HFVLAConfig.decoding must be one of {list(DECODINGS)}, got {self.decoding!r}")
        if self.warm_start_rank not in WARM_START_RANKS:
            raise ConfigError(f"HFVLAConfig.warm_start_rank must be one of {list(WARM_START_RANKS)}, "
                              f"got {self.warm_start_rank!r}")
        for name in ("action_dim", "chunk_size", "n_action_steps", "lora_rank"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"HFVLAConfig.{name} must be a positive integer, got {getattr(self, name)}")
        if self.n_action_bins < 2:
            raise ConfigError(f"HFVLAConfig.n_action_bins must be at least 2, got {self.n_action_bins}")
        if self.n_action_steps > self.chunk_size:
            raise ConfigError(f"HFVLAConfig.n_action_steps={self.n_action_steps} exceeds chunk_size={self.chunk_size}")
        if "{instruction}" not in self.prompt:
            raise ConfigError("HFVLAConfig.prompt must contain '{instruction}'")
        if not isinstance(self.trust_remote_code, bool) or not isinstance(self.trained_with_suggestions, bool):
            raise ConfigError("HFVLAConfig.trust_remote_code and trained_with_suggestions must be true or false")
        if self.backbone == "openvla" and not self.trust_remote_code:
            raise ConfigError(
                "HFVLAConfig.backbone='openvla' loads the modeling code shipped in the checkpoint folder: set "
                "trust_remote_code=True explicitly if you trust that folder (docs/policies.md)."
            )
        if self.norm_stats is not None:
            for key in ("q01", "q99"):
                if len(self.norm_stats.get(key, ())) != self.action_dim:
                    raise ConfigError(f"HFVLAConfig.norm_stats[{key!r}] must hold action_dim={self.action_dim} values")
        if self.device not in ("auto", "cpu", "cuda") and not self.device.startswith("cuda:"):
            raise ConfigError(f"HFVLAConfig.device must be auto, cpu or cuda[:n], got {self.device!r}")
        if self.dtype not in ("auto", "float32", "bfloat16", "float16"):
            raise ConfigError(f"HFVLAConfig.dtype must be auto, float32, bfloat16 or float16, got {self.dtype!r}")

    @property
    def image_keys(self) -> tuple[str, ...]:
        """The cameras a batch must carry (``train_supervised`` and the rollouts ask)."""
        return (self.image_key,)

    def to_dict(self) -> dict:
        return {"type": self.type, **asdict(self)}

    @classmethod
    def from_dict(cls, data: dict) -> "HFVLAConfig":
        return typed_from_dict(cls, data)
