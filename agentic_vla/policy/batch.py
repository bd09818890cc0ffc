"""``PolicyInput``: the model-agnostic batch every policy consumes, and ``collate`` that builds it.

The batch keeps the raw strings (instruction, suggestion, object names) rather than embeddings, so
that each policy tokenises or embeds language its own way (TinyVLA through a frozen sentence
encoder, OpenVLA through its Llama tokenizer), and keeps images as uint8 HWC as the environment
gives them. Objects are padded to the largest count in the batch and masked.

A policy that also looks back (TinyVLA's ``history_steps``) gets an earlier observation of the same
episode in ``history_proprio`` / ``history_object_poses``, laid out as ``proprio`` / ``object_poses``
(``collate(history=...)``); None where the caller has none, which a policy reads as "no motion".
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

OBJECT_POSE_DIM = 14  # pos (3) + quat xyzw (4) + pos relative to the gripper (3) + relative quat (4)


@dataclass
class PolicyInput:
    instructions: list[str]  # (B,)
    suggestions: list[str | None]  # (B,), None: no language correction for that sample
    object_names: list[list[str]]  # (B, N), padded with "" where object_mask is False
    proprio: torch.Tensor  # (B, 9) float32
    object_poses: torch.Tensor  # (B, N, 14) float32, zeros where padded
    object_mask: torch.Tensor  # (B, N) bool, True for a real object
    images: dict[str, torch.Tensor]  # camera key -> (B, H, W, 3) uint8; empty in low-dim mode
    history_proprio: torch.Tensor | None = None  # (B, 9): the proprio of an earlier step
    history_object_poses: torch.Tensor | None = None  # (B, N, 14): the object poses of that step

    def __len__(self) -> int:
        return len(self.instructions)

    @property
    def has_history(self) -> bool:
        """Whether the batch carries an earlier observation (both history fields are set)."""
        return self.history_proprio is not None and self.history_object_poses is not None

    def select(self, index) -> "PolicyInput":
        """The sub-batch at ``index`` (a slice, a list or a 1-D tensor of row ids)."""
        rows = torch.arange(len(self))[index].reshape(-1)
        ids = rows.tolist()
        return PolicyInput(
            instructions=[self.instructions[i] for i in ids],
            suggestions=[self.suggestions[i] for i in ids],
            object_names=[self.object_names[i] for i in ids],
            proprio=self.proprio[rows],
            object_poses=self.object_poses[rows],
            object_mask=self.object_mask[rows],
            images={k: v[rows] for k, v in self.images.items()},
            history_proprio=None if self.history_proprio is None else self.history_proprio[rows],
            history_object_poses=None if self.history_object_poses is None else self.history_object_poses[rows],
        )

    def to(self, device) -> "PolicyInput":
        return replace(
            self,
            proprio=self.proprio.to(device),
            object_poses=self.object_poses.to(device),
            object_mask=self.object_mask.to(device),
            images={k: v.to(device) for k, v in self.images.items()},
            history_proprio=None if self.history_proprio is None else self.history_proprio.to(device),
            history_object_poses=None if self.history_object_poses is None else self.history_object_poses.to(device),
        )


def collate(
    observations: list[dict],
    object_names: list[list[str]],
    instructions: list[str],
    suggestions: list[str | None] | None = None,
    image_keys: tuple[str, ...] = ("agentview_image", "robot0_eye_in_hand_image"),
    history: list[dict] | None = None,
) -> PolicyInput:
    """Stack per-sample observation dicts (numpy, as the environment returns them) into a batch.

    Samples may come from different tasks with different object counts. Camera images are kept for
    every key of ``image_keys`` that all observations carry. ``history``: one earlier observation
    per sample, of the same scene (its proprio and object poses fill the ``history_*`` fields).
    """
    batch_size = len(observations)
    if batch_size == 0:
        raise ValueError("collate needs at least one observation")
    if len(object_names) != batch_size or len(instructions) != batch_size:
        raise ValueError(
            f"collate got {batch_size} observations but {len(object_names)} object-name lists and "
            f"{len(instructions)} instructions: pass one of each per observation"
        )
    if suggestions is None:
        suggestions = [None] * batch_size
    elif len(suggestions) != batch_size:
        raise ValueError(f"collate got {len(suggestions)} suggestions for {batch_size} observations")

    counts = []
    for i, (obs, names) in enumerate(zip(observations, object_names)):
        poses = np.asarray(obs["object_poses"])
        if poses.shape != (len(names), OBJECT_POSE_DIM):
            raise ValueError(
                f"observation {i}: object_poses has shape {poses.shape} but {len(names)} object names "
                f"were given; expected (n_objects, {OBJECT_POSE_DIM}) with one name per row"
            )
        counts.append(len(names))
    n_max = max(max(counts), 1)  # one masked slot keeps the tensors well-formed for object-free scenes

    poses = np.zeros((batch_size, n_max, OBJECT_POSE_DIM), dtype=np.float32)
    mask = np.zeros((batch_size, n_max), dtype=bool)
    padded_names = []
    for i, (obs, names) in enumerate(zip(observations, object_names)):
        poses[i, : counts[i]] = obs["object_poses"]
        mask[i, : counts[i]] = True
        padded_names.append(list(names) + [""] * (n_max - counts[i]))

    history_proprio = history_poses = None
    if history is not None:
        if len(history) != batch_size:
            raise ValueError(f"collate got {len(history)} history observations for {batch_size} observations")
        history_poses = np.zeros_like(poses)
        for i, earlier in enumerate(history):
            earlier_poses = np.asarray(earlier["object_poses"])
            if earlier_poses.shape != (counts[i], OBJECT_POSE_DIM):
                raise ValueError(f"history observation {i}: object_poses has shape {earlier_poses.shape}, but its "
                                 f"observation has {counts[i]} objects: history must come from the same scene")
            history_poses[i, : counts[i]] = earlier_poses
        history_proprio = torch.from_numpy(np.stack([np.asarray(h["proprio"], dtype=np.float32) for h in history]))
        history_poses = torch.from_numpy(history_poses)

    images = {
        key: torch.from_numpy(np.stack([np.asarray(obs[key], dtype=np.uint8) for obs in observations]))
        for key in image_keys
        if all(key in obs for obs in observations)
    }
    return PolicyInput(
        instructions=list(instructions),
        suggestions=list(suggestions),
        object_names=padded_names,
        proprio=torch.from_numpy(np.stack([np.asarray(obs["proprio"], dtype=np.float32) for obs in observations])),
        object_poses=torch.from_numpy(poses),
        object_mask=torch.from_numpy(mask),
        images=images,
        history_proprio=history_proprio,
        history_object_poses=history_poses,
    )
