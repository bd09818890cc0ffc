"""A tiny TinyVLA and hand-built recorded episodes for the GRPO direction and learning tests
(a module of its own: conftest is not importable)."""

from __future__ import annotations

import zlib

import numpy as np
import torch

from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy, collate
from agentic_vla.rollout import Decision, Episode, EpisodeRequest

INSTRUCTION = "reach the cube"
OBJECTS = ("cube",)
IDENTITY_QUAT = [0.0, 0.0, 0.0, 1.0]


class HashTextEncoder:
    """Fixed unit vectors per string. MiniLM costs seconds to load and these tests are about the
    update, not language: any fixed embedding of the one instruction and object name will do."""

    name = "hash-test"

    def __init__(self, dim: int = 8):
        self.dim = dim

    def encode(self, texts: list[str]) -> np.ndarray:
        rows = [np.random.default_rng(zlib.crc32(t.encode())).normal(size=self.dim) for t in texts]
        return np.stack([r / np.linalg.norm(r) for r in rows]).astype(np.float32)


def tiny_policy(seed: int = 0, chunk_size: int = 2, n_bins: int = 8) -> TinyVLAPolicy:
    """A ~10k-parameter TinyVLA: one layer, d_model 16, few bins; eval mode as GRPO runs it."""
    config = TinyVLAConfig(chunk_size=chunk_size, n_action_steps=chunk_size, n_action_bins=n_bins, d_model=16,
                           n_heads=2, n_layers=1, ff_dim=32, text_dim=8, max_objects=2,
                           text_encoder=HashTextEncoder.name)
    torch.manual_seed(seed)
    return TinyVLAPolicy(config, text_encoder=HashTextEncoder(8)).eval()


def observation(x: float, y: float = 0.0) -> dict:
    """Gripper at (x, y, 0.1), a cube at the origin: the low-dim layout the environments give."""
    eef = np.array([x, y, 0.1], dtype=np.float32)
    cube = np.zeros(3, dtype=np.float32)
    pose = np.concatenate([cube, IDENTITY_QUAT, cube - eef, IDENTITY_QUAT]).astype(np.float32)
    return {"proprio": np.concatenate([eef, IDENTITY_QUAT, [0.02, 0.02]]).astype(np.float32),
            "object_poses": pose[None]}


def inputs(observations: list[dict]):
    n = len(observations)
    return collate(observations, [list(OBJECTS)] * n, [INSTRUCTION] * n)


def sample(policy: TinyVLAPolicy, observations: list[dict], temperature: float, generator: torch.Generator):
    """The policy's own sampling: (tokens (B, H, D), log-probs (B, H, D)) as the rollout records them."""
    out = policy.act(inputs(observations), temperature=temperature, generator=generator)
    return out.tokens, out.log_probs


def recorded_episode(obs: dict, tokens: torch.Tensor, log_probs: torch.Tensor, success: bool = False,
                     tag=None) -> Episode:
    """A one-decision episode as ``RolloutEngine`` records it (``record=True``), every action executed."""
    episode = Episode(EpisodeRequest("synthetic/bandit", record=True, tag=tag), INSTRUCTION, OBJECTS,
                      success=success, length=tokens.shape[0])
    episode.decisions.append(Decision(obs, tokens.numpy().astype(np.int64), log_probs.numpy().astype(np.float32),
                                      n_executed=tokens.shape[0]))
    return episode
