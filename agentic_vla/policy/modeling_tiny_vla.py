"""TinyVLA: the embedded default policy, small enough to pre-train and fine-tune on two CPU cores.

Inputs become a short token sequence for a pre-LN transformer encoder:

    [instruction] [suggestion] [proprio] [focus] [object_1 .. object_N] [image cells] [query_1 .. query_H]

* instruction, suggestion: frozen sentence embeddings (MiniLM, 384-d) through their own linear maps;
  a missing suggestion is a learnt "no suggestion" token. With
  ``suggestion_encoding="sentence+words"`` each word of the suggestion is also a token (its own
  MiniLM embedding plus a learnt slot embedding, placed before the queries): sentence embeddings
  barely separate "left" from "right", single words do.
* proprio and each object: an MLP over pose features (positions scaled to O(1), or standardised
  with statistics fitted to the demos: ``state_normalization``; quaternions turned
  into the first two columns of their rotation matrix, which is continuous where quaternions flip
  sign: the Panda's start pose points down, at w ~ 0). An object token adds the embedding of the
  object's name and two scalar features, the cosine similarity of that name to the instruction and
  to the suggestion: the instruction decides which object matters, and this gives attention that
  match from the first step instead of having to learn it from a handful of demos.
* history (``history_steps > 0``): the proprio and object features also carry their change since
  the observation ``history_steps`` earlier (``PolicyInput.history_*``; zero when there is none).
* focus: the object features averaged with softmax(scale * similarity-to-instruction) weights, the
  scale learnt from 10 (near one-hot on the named object at initialisation). On a toy reach task with
  2-4 objects it cut the held-out position-action error by a third against attention alone; every
  object keeps its own token, so tasks that name two objects (pick X, place in Y) lose nothing.
* images (camera mode): a 3-layer CNN shared by the cameras, average-pooled to a grid of cells.
* H learnt query tokens, one per step of the action chunk: their outputs are decoded in parallel
  (OpenVLA-OFT style) into (H, action_dim, n_bins) logits, one 256-way token per action dimension.

The text encoder is held outside the module tree (a plain attribute), so it never appears in
``state_dict``/``parameters`` and checkpoints hold only the ~0.7M trainable weights.
"""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Sequence

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from agentic_vla.errors import ConfigError
from agentic_vla.policy.batch import PolicyInput
from agentic_vla.policy.configuration_tiny_vla import TinyVLAConfig
from agentic_vla.policy.normalize import fit_norm_stats
from agentic_vla.policy.protocol import ActOutput, reconfigure, uniform_noise
from agentic_vla.policy.tokenizer import ActionTokenizer
from agentic_vla.text_encoder import TextEncoder, get_text_encoder

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"

PROPRIO_FEATURES = 3 + 6 + 2  # eef pos, eef rotation (6-d), fingers
OBJECT_FEATURES = 3 + 6 + 3 + 6 + 2  # pos, rot, rel. pos, rel. rot, sim. to instruction / suggestion
OBJECT_POSE_FEATURES = OBJECT_FEATURES - 2  # the part that moves: what history differences
# Token types, added to every token so that the trunk knows what each one is.
INSTRUCTION, SUGGESTION, PROPRIO, FOCUS, OBJECT, IMAGE, QUERY = range(7)
# Config fields read by the forward pass that leave the state dict's shapes as they are: weights
# trained under other values expect other inputs or emit other actions (``weights_interface``).
INTERFACE_FIELDS = ("action_low", "action_high", "action_normalization", "state_normalization", "norm_stats",
                    "position_scale", "relative_position_scale", "object_world_positions", "gripper_scale")
_FILLER_WORDS = frozenset({"the", "a", "an"})


def suggestion_words(text: str | None, limit: int) -> list[str]:
    """The words of a suggestion that become word tokens (lower case, no articles), at most ``limit``."""
    if not text:
        return []
    return [w for w in re.findall(r"[a-z]+", text.lower()) if w not in _FILLER_WORDS][:limit]


def _rot6_quadratic_form() -> tuple[torch.Tensor, torch.Tensor]:
    """Constant and (16, 6) quadratic part of the first two rotation-matrix columns of a unit
    quaternion: col0 = (1 - 2(yy + zz), 2(xy + wz), 2(xz - wy)), col1 = (2(xy - wz), 1 - 2(xx + zz),
    2(yz + wx))."""
    x, y, z, w = range(4)
    terms = {0: [(y, y, -2), (z, z, -2)], 1: [(x, y, 2), (w, z, 2)], 2: [(x, z, 2), (w, y, -2)],
             3: [(x, y, 2), (w, z, -2)], 4: [(x, x, -2), (z, z, -2)], 5: [(y, z, 2), (w, x, 2)]}
    form = torch.zeros(4, 4, 6)
    for column, products in terms.items():
        for i, j, coefficient in products:
            form[i, j, column] += coefficient / 2
            form[j, i, column] += coefficient / 2
    return torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]), form.reshape(16, 6)


_ROT6_CONSTANT, _ROT6_FORM = _rot6_quadratic_form()


def quat_to_rot6(quat_xyzw: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyzw quaternions, any norm -> (..., 6) first two columns of the rotation matrix
    (identity columns for an all-zero padding row).

    One matrix product over the outer product q q^T divided by |q|^2: a few kernels instead of
    ~30 elementwise ones, which dominated a batch-of-one forward."""
    q = quat_xyzw
    squared_norm = (q * q).sum(-1, keepdim=True).clamp_min(1e-16)
    outer = (q.unsqueeze(-1) * q.unsqueeze(-2)).flatten(-2)
    return _ROT6_CONSTANT.to(q) + (outer @ _ROT6_FORM.to(q)) / squared_norm


class _TextTable:
    """Rows of frozen text embeddings, one per distinct string, looked up by a dict.

    Row 0 is all zeros and stands for "" (padded object slots) and None (no suggestion), so those
    never reach the encoder. A forward pass then costs one dict lookup per string.
    """

    def __init__(self, dim: int):
        self.dim = dim
        self.rows = {"": 0}
        self.table = torch.zeros(1, dim)

    def lookup(self, texts: list[str | None], encoder: TextEncoder) -> torch.Tensor:
        new = list(dict.fromkeys(t for t in texts if t is not None and t not in self.rows))
        if new:
            self.rows.update({t: len(self.rows) + i for i, t in enumerate(new)})
            self.table = torch.cat([self.table, torch.from_numpy(encoder.encode(new))])
        index = torch.tensor([0 if t is None else self.rows[t] for t in texts], dtype=torch.long)
        return self.table[index]


class _ImageEncoder(nn.Module):
    def __init__(self, config: TinyVLAConfig):
        super().__init__()
        self.image_size = config.image_size
        self.grid = config.image_grid
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.GELU(),
        )
        self.proj = nn.Linear(64, config.d_model)
        # Where a token comes from (camera, grid cell): pooling throws that away otherwise.
        self.cell_embedding = nn.Parameter(torch.zeros(len(config.image_keys), self.grid**2, config.d_model))

    def forward(self, images: list[torch.Tensor]) -> torch.Tensor:
        """uint8 (B, H, W, 3) per camera -> (B, n_cameras * grid**2, d_model)."""
        tokens = []
        for camera, image in enumerate(images):
            x = image.permute(0, 3, 1, 2).float() / 255.0 - 0.5
            if x.shape[-2:] != (self.image_size, self.image_size):
                x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear",
                                  antialias=True, align_corners=False)
            cells = F.adaptive_avg_pool2d(self.cnn(x), self.grid).flatten(2).transpose(1, 2)
            tokens.append(self.proj(cells) + self.cell_embedding[camera])
        return torch.cat(tokens, dim=1)


def _mlp(n_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, d), nn.GELU(), nn.Linear(d, d))


class TinyVLAPolicy(nn.Module):
    def __init__(self, config: TinyVLAConfig, text_encoder: TextEncoder | None = None):
        super().__init__()
        self.config = config
        self._normalizers: tuple | None = None  # (fields' key, tokenizer, state tensors), see _normalization
        # Loaded lazily: building or loading a policy should not cost the 4 s sentence-transformers import.
        self._text_encoder = text_encoder
        self._texts = _TextTable(config.text_dim)
        d = config.d_model

        self.instruction_proj = nn.Linear(config.text_dim, d)
        self.suggestion_proj = nn.Linear(config.text_dim, d)
        self.no_suggestion = nn.Parameter(torch.zeros(d))
        if config.suggestion_encoding == "sentence+words":
            # Only built when asked: checkpoints of the default encoding keep their exact state_dict.
            self.suggestion_word_proj = nn.Linear(config.text_dim, d)
            self.suggestion_word_slot = nn.Parameter(torch.randn(config.max_suggestion_words, d) * 0.02)
        self.name_proj = nn.Linear(config.text_dim, d)
        history = config.history_steps > 0
        self.proprio_mlp = _mlp(PROPRIO_FEATURES * (2 if history else 1), d)
        object_features = OBJECT_FEATURES + (OBJECT_POSE_FEATURES if history else 0)
        self.object_mlp = _mlp(object_features, d)
        self.focus_scale = nn.Parameter(torch.tensor(10.0))  # cosines differ by ~0.5: softmax near one-hot
        self.focus_mlp = _mlp(object_features, d)
        self.image_encoder = _ImageEncoder(config) if config.use_images else None
        self.type_embedding = nn.Embedding(7, d)
        self.queries = nn.Parameter(torch.randn(config.chunk_size, d) * 0.02)
        layer = nn.TransformerEncoderLayer(
            d, config.n_heads, config.ff_dim, config.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.trunk = nn.TransformerEncoder(layer, config.n_layers, norm=nn.LayerNorm(d), enable_nested_tensor=False)
        self.head = nn.Linear(d, config.action_dim * config.n_action_bins)

    # ------------------------------------------------------------------ inputs
    @property
    def text_encoder(self) -> TextEncoder:
        if self._text_encoder is None:
            self._text_encoder = get_text_encoder(self.config.text_encoder)
        if self._text_encoder.dim != self.config.text_dim:
            raise ConfigError(
                f"Text encoder {self._text_encoder.name!r} gives {self._text_encoder.dim}-d embeddings but "
                f"TinyVLAConfig.text_dim={self.config.text_dim}: set text_dim={self._text_encoder.dim}."
            )
        return self._text_encoder

    def _normalization(self) -> tuple[ActionTokenizer, dict[str, tuple[torch.Tensor, torch.Tensor]] | None]:
        """The action tokenizer and the state's (mean, std) tensors for the current config, rebuilt
        whenever a field they are built from differs from the last build's, whether ``reconfigure``
        replaced the config or a caller set a field on it in place."""
        c = self.config
        key = json.dumps([c.n_action_bins, c.action_low, c.action_high, c.action_normalization,
                          c.state_normalization, c.norm_stats], sort_keys=True, default=str)
        if self._normalizers is None or self._normalizers[0] != key:
            stats = c.norm_stats or {}
            missing = [name for name, mode, key in (("action_normalization", c.action_normalization, "action"),
                                                    ("state_normalization", c.state_normalization, "state"))
                       if mode != "none" and key not in stats]
            if missing:
                raise ConfigError(f"TinyVLAConfig.{missing[0]} is set but norm_stats has not been fitted: train the "
                                  "policy (train_supervised fits them from its demos) or load a trained checkpoint")
            if c.action_normalization != "none":
                tokenizer = ActionTokenizer(c.n_action_bins, stats["action"]["low"], stats["action"]["high"])
            else:
                tokenizer = ActionTokenizer(c.n_action_bins, c.action_low, c.action_high)
            state = None
            if c.state_normalization != "none":
                state = {name: (torch.tensor(entry["mean"]), torch.tensor(entry["std"]))
                         for name, entry in stats["state"].items()}
            self._normalizers = (key, tokenizer, state)
        return self._normalizers[1], self._normalizers[2]

    @property
    def tokenizer(self) -> ActionTokenizer:
        return self._normalization()[0]

    def fit_normalization(self, demos) -> bool:
        """Fit ``norm_stats`` on ``demos`` when a normalisation is asked for and none is fitted yet
        (a fine-tuning run keeps its base's); True when it fitted."""
        c = self.config
        if c.norm_stats is not None or (c.action_normalization == "none" and c.state_normalization == "none"):
            return False
        reconfigure(self, norm_stats=fit_norm_stats(demos, c.action_normalization, c.state_normalization))
        return True

    def weights_interface(self) -> str | None:
        """A key for the config fields that change what the weights mean without changing their
        shapes (action bins, normalisation statistics, input scales; the history scale when there
        is history); None when all are at their defaults, as every checkpoint from before them is."""
        c, default = self.config, TinyVLAConfig()
        fields = list(INTERFACE_FIELDS) + (["history_scale"] if c.history_steps > 0 else [])
        values = {name: getattr(c, name) for name in fields}
        if values == {name: getattr(default, name) for name in fields}:
            return None
        text = json.dumps(values, sort_keys=True, default=str)
        return "tiny_vla:" + hashlib.sha256(text.encode()).hexdigest()[:16]

    def _scaled(self, values: torch.Tensor, name: str, scale: float) -> torch.Tensor:
        """Positions in metres -> features: standardised by the fitted stats, or times ``scale``."""
        state = self._normalization()[1]
        if state is None:
            return values * scale
        mean, std = state[name]
        return (values - mean.to(values)) / std.to(values)

    def embed_texts(self, texts: list[str | None]) -> torch.Tensor:
        """Frozen (n, text_dim) embeddings; "" and None give zeros."""
        return self._texts.lookup(texts, self.text_encoder).to(self.head.weight.device)

    def _proprio_features(self, proprio: torch.Tensor) -> torch.Tensor:
        c = self.config
        return torch.cat(
            [self._scaled(proprio[..., 0:3], "eef_pos", c.position_scale), quat_to_rot6(proprio[..., 3:7]),
             self._scaled(proprio[..., 7:9], "fingers", c.gripper_scale)],
            dim=-1,
        )

    def _object_features(self, poses: torch.Tensor, sim_instruction, sim_suggestion) -> torch.Tensor:
        s = self.config.position_scale
        r = s if self.config.relative_position_scale is None else self.config.relative_position_scale
        world = (self._scaled(poses[..., 0:3], "object_pos", s) if self.config.object_world_positions
                 else torch.zeros_like(poses[..., 0:3]))
        return torch.cat(
            [world, quat_to_rot6(poses[..., 3:7]), self._scaled(poses[..., 7:10], "object_rel_pos", r),
             quat_to_rot6(poses[..., 10:14]),
             sim_instruction.unsqueeze(-1), sim_suggestion.unsqueeze(-1)],
            dim=-1,
        )

    def _with_motion(self, batch: PolicyInput, proprio: torch.Tensor, objects: torch.Tensor):
        """The features with their change since the history observation appended (x history_scale);
        a batch without history (an episode's first step, a caller that keeps none) shows no motion."""
        if not batch.has_history:
            proprio_motion = torch.zeros_like(proprio)
            object_motion = torch.zeros_like(objects[..., :OBJECT_POSE_FEATURES])
        else:
            device = proprio.device
            earlier = self._object_features(batch.history_object_poses.to(device), objects[..., -2], objects[..., -1])
            proprio_motion = proprio - self._proprio_features(batch.history_proprio.to(device))
            object_motion = (objects - earlier)[..., :OBJECT_POSE_FEATURES]
        scale = self.config.history_scale
        return torch.cat([proprio, scale * proprio_motion], -1), torch.cat([objects, scale * object_motion], -1)

    def _tokens(self, batch: PolicyInput) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, L, d) input tokens and the (B, L) key padding mask (True = ignore)."""
        c = self.config
        B, N = batch.object_mask.shape
        if N > c.max_objects:
            raise ConfigError(
                f"The batch holds scenes with {N} objects but TinyVLAConfig.max_objects={c.max_objects}: "
                "raise max_objects, or check that the environment lists only task-relevant objects."
            )
        device = self.head.weight.device
        instruction = self.embed_texts(batch.instructions)
        suggestion = self.embed_texts(batch.suggestions)
        names = self.embed_texts([n for row in batch.object_names for n in row]).view(B, N, -1)
        has_suggestion = torch.tensor([s is not None for s in batch.suggestions], device=device)

        # Unit-norm embeddings: these dot products are cosine similarities (0 for padding/None).
        sim_instruction = torch.einsum("bnd,bd->bn", names, instruction)
        sim_suggestion = torch.einsum("bnd,bd->bn", names, suggestion)
        features = self._object_features(batch.object_poses.to(device), sim_instruction, sim_suggestion)
        proprio = self._proprio_features(batch.proprio.to(device))
        if c.history_steps > 0:
            proprio, features = self._with_motion(batch, proprio, features)
        objects = self.name_proj(names) + self.object_mlp(features)
        mask = batch.object_mask.to(device)
        weights = torch.softmax((self.focus_scale * sim_instruction).masked_fill(~mask, -1e9), dim=-1)
        focus = self.focus_mlp(torch.einsum("bn,bnf->bf", weights, features))
        suggestion_token = torch.where(
            has_suggestion.unsqueeze(-1), self.suggestion_proj(suggestion), self.no_suggestion.expand(B, -1)
        )
        parts = [
            (self.instruction_proj(instruction).unsqueeze(1), INSTRUCTION),
            (suggestion_token.unsqueeze(1), SUGGESTION),
            (self.proprio_mlp(proprio).unsqueeze(1), PROPRIO),
            (focus.unsqueeze(1), FOCUS),
            (objects, OBJECT),
        ]
        if self.image_encoder is not None:
            missing = [k for k in c.image_keys if k not in batch.images]
            if missing:
                raise ConfigError(
                    f"TinyVLAConfig.use_images=True but the batch has no {missing}: run the environment in "
                    "camera mode, or train a low-dim policy (use_images=False)."
                )
            parts.append((self.image_encoder([batch.images[k].to(device) for k in c.image_keys]), IMAGE))
        words = None
        if c.suggestion_encoding == "sentence+words":
            words = [suggestion_words(s, c.max_suggestion_words) for s in batch.suggestions]
            W = max(1, max(len(w) for w in words))  # one masked slot when no sample has a suggestion
            embedded = self.embed_texts([w for row in words for w in row + [""] * (W - len(row))]).view(B, W, -1)
            parts.append((self.suggestion_word_proj(embedded) + self.suggestion_word_slot[:W], SUGGESTION))
        parts.append((self.queries.expand(B, -1, -1), QUERY))

        tokens = torch.cat([x + self.type_embedding.weight[kind] for x, kind in parts], dim=1)
        ignore = torch.zeros(B, tokens.shape[1], dtype=torch.bool, device=device)
        first_object = 4  # after instruction, suggestion, proprio, focus
        ignore[:, first_object : first_object + N] = ~batch.object_mask.to(device)
        if words is not None:
            first_word = tokens.shape[1] - c.chunk_size - W  # just before the queries
            slots = torch.arange(W, device=device).unsqueeze(0)
            counts = torch.tensor([len(w) for w in words], device=device)
            ignore[:, first_word : first_word + W] = slots >= counts.unsqueeze(1)
        return tokens, ignore

    # ------------------------------------------------------------------ outputs
    def forward(self, batch: PolicyInput) -> torch.Tensor:
        """Action-token logits (B, chunk_size, action_dim, n_action_bins)."""
        c = self.config
        tokens, ignore = self._tokens(batch)
        hidden = self.trunk(tokens, src_key_padding_mask=ignore)[:, -c.chunk_size :]
        return self.head(hidden).view(len(batch), c.chunk_size, c.action_dim, c.n_action_bins)

    def token_log_probs(self, batch: PolicyInput, temperature: float = 1.0) -> torch.Tensor:
        """log softmax(logits / temperature) over the bins: (B, H, action_dim, n_bins)."""
        if not temperature > 0:
            raise ValueError(f"temperature must be positive (use greedy=True for argmax), got {temperature}")
        return torch.log_softmax(self(batch) / temperature, dim=-1)

    @torch.no_grad()
    def act(self, batch: PolicyInput, temperature: float = 1.0, greedy: bool = False,
            generator: torch.Generator | Sequence[torch.Generator] | None = None) -> ActOutput:
        """Sample a chunk per sample. Log-probs are under softmax(logits / temperature), greedy or not.

        ``generator``: one for the whole batch, or a sequence of one per sample (what the rollout
        engine passes, so that a sample's draws do not depend on its batch neighbours).
        """
        log_probs = self.token_log_probs(batch, temperature)
        if greedy:
            tokens = log_probs.argmax(dim=-1)
        else:
            # Gumbel-max: argmax(log p + Gumbel noise) is an exact categorical sample, and 2-3x faster
            # on CPU than torch.multinomial over B*H*7 rows.
            uniform = uniform_noise(log_probs.shape, generator, log_probs.device)
            gumbel = -torch.log(-torch.log(uniform.clamp_(min=torch.finfo(uniform.dtype).tiny)))
            tokens = (log_probs + gumbel).argmax(dim=-1)
        return ActOutput(
            actions=self.tokenizer.decode(tokens),
            tokens=tokens,
            log_probs=log_probs.gather(-1, tokens.unsqueeze(-1)).squeeze(-1),
        )

    def log_prob(self, batch: PolicyInput, tokens: torch.Tensor, temperature: float = 1.0) -> torch.Tensor:
        """Differentiable (B, H, action_dim) log-probabilities of ``tokens``."""
        log_probs = self.token_log_probs(batch, temperature)
        return log_probs.gather(-1, tokens.to(log_probs.device).long().unsqueeze(-1)).squeeze(-1)

    def entropy(self, batch: PolicyInput, temperature: float = 1.0) -> torch.Tensor:
        log_probs = self.token_log_probs(batch, temperature)
        return -(log_probs.exp() * log_probs).sum(dim=-1)

    # ------------------------------------------------------------------ persistence
    def save(self, directory: str | Path) -> None:
        """``config.json`` plus ``model.safetensors`` (trainable weights only, no text encoder)."""
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        (directory / CONFIG_FILE).write_text(json.dumps(self.config.to_dict(), indent=2) + "\n")
        weights = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(weights, directory / WEIGHTS_FILE, metadata={"format": "pt", "policy_type": self.config.type})

    @classmethod
    def load(cls, directory: str | Path, text_encoder: TextEncoder | None = None) -> "TinyVLAPolicy":
        """The policy saved in ``directory``, in eval mode."""
        directory = Path(directory)
        for name in (CONFIG_FILE, WEIGHTS_FILE):
            if not (directory / name).is_file():
                raise ConfigError(f"No TinyVLA checkpoint in {directory}: {name} is missing")
        config = TinyVLAConfig.from_dict(json.loads((directory / CONFIG_FILE).read_text()))
        policy = cls(config, text_encoder=text_encoder)
        policy.load_state_dict(load_file(directory / WEIGHTS_FILE))
        return policy.eval()
