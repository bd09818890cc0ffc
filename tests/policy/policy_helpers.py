"""Toy observations and demos for the policy tests (a module of its own: conftest is not importable)."""

import numpy as np

from agentic_vla.data.demo import Demo

NAMES = ["alphabet soup", "milk", "black bowl 1", "ketchup", "basket"]
IDENTITY_QUAT = np.array([0.0, 0.0, 0.0, 1.0], dtype=np.float32)


def random_observation(rng: np.random.Generator, n_objects: int) -> dict:
    return {
        "proprio": rng.normal(size=9).astype(np.float32),
        "object_poses": rng.normal(size=(n_objects, 14)).astype(np.float32),
    }


def reach_demo(rng: np.random.Generator, T: int = 30) -> Demo:
    """A toy episode: move the gripper to the instructed object among 2-4, close when there.

    The action depends on the relative position of the object the instruction names, so a policy
    can only fit it by conditioning the objects on the instruction.
    """
    k = int(rng.integers(2, 5))
    names = [NAMES[i] for i in rng.choice(len(NAMES), size=k, replace=False)]
    target = int(rng.integers(k))
    objects = rng.uniform(-0.2, 0.2, size=(k, 3)).astype(np.float32)
    eef = np.array([0.0, 0.0, 0.2], dtype=np.float32)
    proprio, poses, actions = [], [], []
    for _ in range(T):
        rel = objects - eef
        poses.append(np.concatenate([objects, np.tile(IDENTITY_QUAT, (k, 1)), rel, np.tile(IDENTITY_QUAT, (k, 1))], 1))
        proprio.append(np.concatenate([eef, IDENTITY_QUAT, [0.039, 0.039]]).astype(np.float32))
        action = np.zeros(7, dtype=np.float32)
        action[:3] = np.clip(10 * rel[target], -1, 1)
        action[6] = 1.0 if np.linalg.norm(rel[target]) < 0.03 else -1.0
        actions.append(action)
        eef = eef + 0.0125 * action[:3]
    return Demo(
        task_name="reach",
        instruction=f"pick up the {names[target]}",
        actions=np.stack(actions),
        obs={"proprio": np.stack(proprio), "object_poses": np.stack(poses).astype(np.float32)},
        object_names=names,
    )
