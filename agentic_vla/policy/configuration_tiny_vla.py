"""Configuration of the embedded default policy, ``TinyVLAPolicy``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from agentic_vla.config import check_choices, choices, non_negative_int, positive_ints, typed_from_dict
from agentic_vla.errors import ConfigError
from agentic_vla.policy.normalize import ACTION_MODES, STATE_MODES, check_norm_stats
from agentic_vla.policy.temporal_ensemble import check_coeff
from agentic_vla.text_encoder import DEFAULT_TEXT_ENCODER

IMAGE_KEYS = ("agentview_image", "robot0_eye_in_hand_image")
SUGGESTION_ENCODINGS = ("sentence", "sentence+words")


@dataclass
class TinyVLAConfig:
    type = "tiny_vla"  # class attribute, not a field: the key ``load_policy`` dispatches on

    # --- actions (OpenVLA-OFT layout: a chunk of 7-dim actions, every dimension a 256-way token)
    action_dim: int = 7
    # 8, as OpenVLA-OFT and SimpleVLA-RL use on LIBERO: chunks are the usual remedy for weak
    # per-step BC from few demos (PLATFORM.md), and 8 steps (0.4 s at 20 Hz) is short enough for
    # the scripted experts' feedback-driven motions to stay predictable from one observation.
    # It also means 8x fewer policy decisions per episode for GRPO to credit.
    chunk_size: int = 8
    # How many actions of each chunk an executor runs before it asks the policy again.
    n_action_steps: int = 8
    # ACT's temporal ensembling (agentic_vla.policy.temporal_ensemble): None runs chunks as they
    # come; a coefficient >= 0 asks the policy every step (n_action_steps=1) and executes the
    # weighted mean of the chunks covering that step. Evaluation only: GRPO cannot credit it.
    temporal_ensemble_coeff: float | None = None
    n_action_bins: int = 256
    action_low: float = -1.0
    action_high: float = 1.0

    # --- observations (the environments' low-dim vocabulary, see agentic_vla.envs)
    proprio_dim: int = 9  # eef pos (3) + eef quat xyzw (4) + finger qpos (2)
    object_pose_dim: int = 14  # pos (3) + quat (4) + pos rel. to gripper (3) + rel. quat (4)
    max_objects: int = 16  # LIBERO scenes hold up to ~12 objects
    # Metres to O(1) features: tabletop distances are 0.01-0.3 m, fingers 0.001-0.04 m.
    position_scale: float = 10.0
    # Scale of the object-minus-gripper positions alone (None: position_scale). Larger makes the
    # centimetres that decide a grasp O(1) features instead of O(0.1).
    relative_position_scale: float | None = None
    # False zeroes the objects' table positions, leaving their offsets from the gripper: a policy
    # can then not key a grasp on where an object lies, only on where it lies from the hand.
    object_world_positions: bool = True
    gripper_scale: float = 25.0
    # Per-dimension normalisation fitted to the demos (agentic_vla.policy.normalize), held in
    # norm_stats and fitted by ``train_supervised`` when it is None. "min_max" / "q01_q99" cut each
    # action dimension's bins over the demos' range instead of [action_low, action_high]; "mean_std"
    # standardises the positions (hand, fingers, objects, offsets) instead of the fixed scales above.
    # Observation history: > 0 also shows the policy the observation history_steps steps earlier
    # (agentic_vla.policy.history), as the change of every position feature since then, times
    # history_scale (centimetres of motion over a chunk become O(1) features). 0 (the default) sees
    # the current observation alone. A chunk executed open loop cannot tell from one state whether the
    # hand is still moving or has stopped, or the fingers closing or holding: the motion says which.
    history_steps: int = 0
    history_scale: float = 10.0
    action_normalization: str = field(default="none", metadata=choices(ACTION_MODES))
    state_normalization: str = field(default="none", metadata=choices(STATE_MODES))
    norm_stats: dict | None = None

    # --- language
    text_encoder: str = DEFAULT_TEXT_ENCODER
    text_dim: int = 384
    # How a suggestion enters: "sentence" (one token, its sentence embedding: the default, and how
    # every earlier checkpoint was trained) or "sentence+words" (also one token per word, each word
    # embedded on its own). MiniLM puts "move the gripper left toward the cube" and "... right ..."
    # at cosine 0.99, the words "left" and "right" alone at 0.41: the direction word is nearly lost
    # in the sentence embedding (docs/lge.md).
    suggestion_encoding: str = "sentence"
    max_suggestion_words: int = 12
    # Set by ``train_supervised`` when it trains with hindsight suggestions. Without that training
    # the suggestion input was never learnt, so LGE checks this before acting on suggestions
    # (``ExplorationConfig.untrained_base``). Checkpoints from before the field read as False.
    trained_with_suggestions: bool = False

    # --- images (camera mode only)
    use_images: bool = False
    image_keys: tuple[str, ...] = IMAGE_KEYS
    image_size: int = 64  # images are resized to image_size x image_size before the CNN
    image_grid: int = 2  # each camera becomes image_grid**2 tokens (pooled CNN cells)

    # --- transformer trunk
    d_model: int = 128
    n_heads: int = 4
    n_layers: int = 2
    ff_dim: int = 256
    # Off by default: RL must run without it anyway (see protocol.py), and position noise
    # regularises the few-demo BC instead.
    dropout: float = 0.0

    def __post_init__(self) -> None:
        self.image_keys = tuple(self.image_keys)
        positive = ["action_dim", "chunk_size", "n_action_steps", "proprio_dim", "object_pose_dim",
                    "max_objects", "text_dim", "image_size", "image_grid", "d_model", "n_heads",
                    "n_layers", "ff_dim"]
        positive_ints(self, *positive)
        if self.suggestion_encoding not in SUGGESTION_ENCODINGS:
            raise ConfigError(f"TinyVLAConfig.suggestion_encoding must be one of {list(SUGGESTION_ENCODINGS)}, "
                              f"got {self.suggestion_encoding!r}")
        for name in ("trained_with_suggestions", "object_world_positions"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"TinyVLAConfig.{name} must be true or false, got {getattr(self, name)!r}")
        check_choices(self)
        if self.norm_stats is not None:
            check_norm_stats(self.norm_stats, self.action_normalization, self.state_normalization, self.action_dim,
                             "TinyVLAConfig")
        non_negative_int(self.history_steps, "TinyVLAConfig.history_steps",
                         zero="shows no history (8: the previous chunk's observation)")
        if self.history_steps % self.n_action_steps:
            raise ConfigError(
                f"TinyVLAConfig.history_steps={self.history_steps} is not a multiple of n_action_steps="
                f"{self.n_action_steps}: a rollout only observes the steps where the policy is asked, so it "
                "could not show the observation training paired with each step; pick a multiple, or 0."
            )
        if not self.history_scale > 0:
            raise ConfigError(f"TinyVLAConfig.history_scale must be positive, got {self.history_scale!r}")
        if self.max_suggestion_words < 1:
            raise ConfigError(f"TinyVLAConfig.max_suggestion_words must be positive, got {self.max_suggestion_words}")
        if self.n_action_bins < 2:
            raise ConfigError(f"TinyVLAConfig.n_action_bins must be at least 2, got {self.n_action_bins}")
        if self.n_action_steps > self.chunk_size:
            raise ConfigError(
                f"TinyVLAConfig.n_action_steps={self.n_action_steps} exceeds chunk_size={self.chunk_size}: "
                "an executor cannot run more actions than a chunk holds; lower n_action_steps or raise chunk_size."
            )
        if self.temporal_ensemble_coeff is not None:
            check_coeff(self.temporal_ensemble_coeff)
            if self.n_action_steps != 1:
                raise ConfigError(
                    f"TinyVLAConfig.temporal_ensemble_coeff={self.temporal_ensemble_coeff} needs n_action_steps=1 "
                    f"(the policy is asked every step), got {self.n_action_steps}: set n_action_steps=1, or "
                    "temporal_ensemble_coeff=None to run chunks as they come."
                )
        if not self.action_high > self.action_low:
            raise ConfigError(
                f"TinyVLAConfig needs action_high > action_low, got [{self.action_low}, {self.action_high}]"
            )
        if self.proprio_dim != 9 or self.object_pose_dim != 14:
            raise ConfigError(
                "TinyVLAConfig: proprio_dim must be 9 and object_pose_dim 14 (the environments' layout, "
                f"with quaternions at fixed offsets); got {self.proprio_dim} and {self.object_pose_dim}."
            )
        if self.d_model % self.n_heads:
            raise ConfigError(
                f"TinyVLAConfig.d_model={self.d_model} is not divisible by n_heads={self.n_heads}: "
                "pick n_heads among the divisors of d_model (e.g. 4 for 128)."
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"TinyVLAConfig.dropout must lie in [0, 1), got {self.dropout}")
        if self.position_scale <= 0 or self.gripper_scale <= 0:
            raise ConfigError("TinyVLAConfig.position_scale and gripper_scale must be positive")
        if self.relative_position_scale is not None and not self.relative_position_scale > 0:
            raise ConfigError(f"TinyVLAConfig.relative_position_scale must be positive or None (position_scale), "
                              f"got {self.relative_position_scale!r}")
        if self.use_images:
            if not self.image_keys:
                raise ConfigError("TinyVLAConfig.use_images=True needs at least one camera in image_keys")
            if self.image_size < 16 * self.image_grid:
                raise ConfigError(
                    f"TinyVLAConfig.image_size={self.image_size} is too small for the CNN (3 stride-2 "
                    f"layers) and image_grid={self.image_grid}: use image_size >= {16 * self.image_grid}."
                )

    def to_dict(self) -> dict:
        return {"type": self.type, **asdict(self), "image_keys": list(self.image_keys)}

    @classmethod
    def from_dict(cls, data: dict) -> "TinyVLAConfig":
        return typed_from_dict(cls, data)
