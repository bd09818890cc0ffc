"""Hindsight suggestion relabelling: teach the policy, during SFT, to follow suggestions.

Demonstrations carry no suggestions, so a policy pre-trained on them learns to ignore its
suggestion token, and Language-Guided Exploration would then change nothing. Relabelling fixes
that from the demos alone: for a demo step t, the motion the expert actually made over the next
chunk (a[t : t + H]) is described with the exploration critics' own phrases
(``agentic_vla.critics.exploration.motion_phrase`` / ``grip_phrase``), naming the object the
instruction names, and attached to the training sample with some probability. A suggestion is
then, by construction, a true description of the action the policy must output:

* the gripper command flips within the chunk (open -> close or close -> open): "close the gripper
  on the cube" / "open the gripper to release the cube";
* otherwise, if the expert moved at all (mean |dx| + |dy| + |dz| per step of at least
  ``min_motion``), the summed translation, across or up/down, never both, as the scene critic
  advises: across ("move the gripper left toward the cube", or while the gripper is closed,
  holding, "move the bowl forward toward the plate") when it is at least half the vertical
  motion, else vertical ("lower the gripper toward the cube", "lift the cube up");
* a step where the expert barely moves gets no suggestion.

Perturbed demos (``agentic_vla.experts.perturb``) list their detours: a step inside a detour is
labelled with the detour's own direction (the motion over the rest of the detour, which is what
was done there, whatever the expert would have done), and the hindsight window of a step before
a detour stops where the detour starts, so the expert's motion is described, not the detour's.
A detour is an arbitrary choice that only its suggestion explains, so ``detour_mask`` lets
training count a detour's actions only for samples inside it that carry its suggestion
(``train_supervised`` does).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import torch

from agentic_vla.critics.exploration import grip_phrase, motion_phrase
from agentic_vla.critics.matching import content_words
from agentic_vla.data.demo import Demo
from agentic_vla.experts.perturb import DIRECTIONS, demo_detours
from agentic_vla.policy.batch import PolicyInput


def instructed_objects(instruction: str, object_names: list[str]) -> tuple[str | None, str]:
    """(what the instruction acts on, its target or ""), in the instruction's words: the scene
    objects at least half of whose name words the instruction uses, in the order it mentions them
    ("pick up the black bowl and place it on the plate" with "akita black bowl", "plate" ->
    "black bowl", "plate"). A longer name wins a tie at the same position only if it is used in full."""
    text, said = instruction.lower(), content_words(instruction)
    found = []
    for name in object_names:
        words = content_words(name)
        used = words & said
        if used and len(used) >= len(words) / 2:
            # Folding only strips suffixes, so every content word is a prefix of a word in the text.
            phrase = " ".join(w for w in name.lower().split() if content_words(w) & used)
            found.append((min(text.find(w) for w in used), len(words) - len(used), len(words), phrase))
    found.sort()
    phrases = list(dict.fromkeys(f[3] for f in found))
    return (phrases[0] if phrases else None), (phrases[1] if len(phrases) > 1 else "")


def hindsight_suggestion(chunk: np.ndarray, previous_grip: float, thing: str, target: str = "",
                         min_motion: float = 0.1) -> str | None:
    """The suggestion that describes a demonstrated chunk of actions (H, 7), or None.

    ``previous_grip`` is the gripper command before the chunk (the previous action's; for the
    first step, the chunk's own first command).
    """
    chunk = np.asarray(chunk, dtype=np.float64)
    grips = np.concatenate([[previous_grip], chunk[:, 6]])
    closed = grips > 0
    if closed[-1] != closed[0]:
        return grip_phrase(bool(closed[-1]), thing)[0]
    translation = chunk[:, :3].sum(axis=0)
    if np.abs(chunk[:, :3]).sum(axis=1).mean() < min_motion or not np.any(translation):
        return None
    # Horizontal or vertical, never both, as the scene critic advises: across when the chunk
    # moves across at least half as much as it rises or descends.
    across = np.linalg.norm(translation[:2]) >= 0.5 * abs(translation[2])
    moved = translation * ([1, 1, 0] if across else [0, 0, 1])
    return motion_phrase(moved, thing, target, holding=bool(closed[0]))[0]


def hindsight_suggestions(demos: list[Demo], horizon: int, min_motion: float = 0.1) -> list[str | None]:
    """One suggestion (or None) per demo step, in ``build_chunk_dataset``'s row order."""
    out: list[str | None] = []
    for demo in demos:
        thing, target = instructed_objects(demo.instruction, list(demo.object_names))
        T = len(demo)
        detours = demo_detours(demo)
        in_detour = np.full(T, -1)
        for k, d in enumerate(detours):
            in_detour[d.start:d.stop] = k
        for t in range(T):
            if thing is None:  # the instruction names no scene object: nothing to say it about
                out.append(None)
                continue
            previous = demo.actions[t - 1, 6] if t > 0 else demo.actions[0, 6]
            if in_detour[t] >= 0:
                detour = detours[in_detour[t]]
                # The detour's own direction: its recorded actions move that way by construction.
                out.append(motion_phrase(np.asarray(DIRECTIONS[detour.direction]), thing, target,
                                         holding=bool(demo.actions[t, 6] > 0))[0])
                continue
            stop = t + horizon
            upcoming = [d.start for d in detours if d.start > t]
            if upcoming:
                stop = min(stop, upcoming[0])
            out.append(hindsight_suggestion(demo.actions[t:stop], previous, thing, target, min_motion))
    return out


def detour_mask(demos: list[Demo], horizon: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two (N, horizon) bool masks, in ``build_chunk_dataset``'s row order: where step t + h of a
    sample's target chunk lies inside a detour of its demo, and where that detour also holds step t
    (so that the sample's own hindsight suggestion names it). All False for plain demos."""
    inside, same = [], []
    for demo in demos:
        T = len(demo)
        ids = np.full(T + horizon, -1)
        for k, d in enumerate(demo_detours(demo)):
            ids[d.start:d.stop] = k
        chunk = ids[np.arange(T)[:, None] + np.arange(horizon)[None, :]]
        inside.append(torch.from_numpy(chunk >= 0))
        same.append(torch.from_numpy((chunk >= 0) & (chunk == ids[:T, None])))
    return torch.cat(inside), torch.cat(same)


def attach_suggestions(batch: PolicyInput, suggestions: list[str | None], fraction: float,
                       generator: torch.Generator) -> PolicyInput:
    """The batch with each sample's hindsight suggestion attached with probability ``fraction``;
    the other samples keep no suggestion, so the policy still acts on the instruction alone."""
    keep = (torch.rand(len(batch), generator=generator) < fraction).tolist()
    return replace(batch, suggestions=[s if k else None for s, k in zip(suggestions, keep)])
