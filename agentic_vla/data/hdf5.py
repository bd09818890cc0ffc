"""Demonstrations in the robomimic HDF5 layout that robosuite's and LIBERO's datasets share.

    data                       attrs: env_args (JSON), problem_info (JSON, holds language_instruction),
                                      total, num_demos, macros_image_convention, agentic_vla (JSON)
    data/demo_<i>              attrs: num_samples, init_state_index
    data/demo_<i>/actions      (T, 7) float
    data/demo_<i>/rewards      (T,)
    data/demo_<i>/dones        (T,)
    data/demo_<i>/states       (T, S) flattened MuJoCo states
    data/demo_<i>/obs/...      one dataset per observation key

Observation keys written: LIBERO's own names (``ee_pos``, ``ee_ori`` (axis-angle), ``gripper_states``,
``agentview_rgb``, ``eye_in_hand_rgb``) so other LIBERO tooling reads our files, plus this project's
``proprio`` and ``object_poses`` (object-centric state; the object names are in the agentic_vla attr).
Images are written upright (``macros_image_convention = "opencv"``); LIBERO's released datasets
are stored upside down ("opengl"), and ``read_demos`` flips those, so a user with the real LIBERO
datasets loads them through the same reader (camera mode only: they carry no object states).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import h5py
import numpy as np

from agentic_vla.data.demo import Demo

# Our observation key -> LIBERO dataset key, for the images.
_IMAGE_KEYS = {"agentview_image": "agentview_rgb", "robot0_eye_in_hand_image": "eye_in_hand_rgb"}
_FROM_LIBERO_KEYS = {v: k for k, v in _IMAGE_KEYS.items()}
FORMAT_VERSION = 1


def _quat_xyzw_to_axis_angle(quat: np.ndarray) -> np.ndarray:
    quat = np.asarray(quat, dtype=np.float64)
    quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
    w = np.clip(quat[..., 3], -1.0, 1.0)
    angle = 2.0 * np.arccos(w)
    s = np.sqrt(np.maximum(1.0 - w * w, 0.0))
    axis = np.where(s[..., None] > 1e-8, quat[..., :3] / np.maximum(s[..., None], 1e-8), 0.0)
    return (axis * angle[..., None]).astype(np.float32)


def _axis_angle_to_quat_xyzw(axis_angle: np.ndarray) -> np.ndarray:
    axis_angle = np.asarray(axis_angle, dtype=np.float64)
    angle = np.linalg.norm(axis_angle, axis=-1, keepdims=True)
    axis = np.where(angle > 1e-8, axis_angle / np.maximum(angle, 1e-8), 0.0)
    return np.concatenate([axis * np.sin(angle / 2), np.cos(angle / 2)], axis=-1).astype(np.float32)


def write_demos(path: str | os.PathLike, demos: list[Demo], *, env_args: dict | None = None) -> Path:
    """Write demos of one task to ``path`` (atomically: a partial file never replaces a good one)."""
    if not demos:
        raise ValueError("write_demos needs at least one demo")
    tasks = {d.task_name for d in demos}
    if len(tasks) != 1:
        raise ValueError(f"one HDF5 file holds one task's demos; got {sorted(tasks)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    first = demos[0]
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps(env_args or {"env_name": first.task_name, "type": "agentic_vla"})
        data.attrs["problem_info"] = json.dumps({"problem_name": first.task_name,
                                                 "language_instruction": first.instruction})
        data.attrs["macros_image_convention"] = "opencv"
        data.attrs["num_demos"] = len(demos)
        data.attrs["total"] = int(sum(len(d) for d in demos))
        data.attrs["agentic_vla"] = json.dumps({"format_version": FORMAT_VERSION, "task_name": first.task_name,
                                                "object_names": list(first.object_names)})
        for i, demo in enumerate(demos):
            group = data.create_group(f"demo_{i}")
            group.attrs["num_samples"] = len(demo)
            for key, value in demo.attrs.items():
                group.attrs[key] = value
            group.create_dataset("actions", data=demo.actions)
            group.create_dataset("rewards", data=np.asarray(demo.rewards, dtype=np.float32))
            group.create_dataset("dones", data=np.asarray(demo.dones, dtype=np.int64))
            if demo.states is not None:
                group.create_dataset("states", data=np.asarray(demo.states))
            obs = group.create_group("obs")
            for key, value in demo.obs.items():
                name = _IMAGE_KEYS.get(key, key)
                compression = "gzip" if value.dtype == np.uint8 else None
                obs.create_dataset(name, data=value, compression=compression)
            if "proprio" in demo.obs:
                proprio = demo.obs["proprio"]
                obs.create_dataset("ee_pos", data=proprio[:, 0:3])
                obs.create_dataset("ee_ori", data=_quat_xyzw_to_axis_angle(proprio[:, 3:7]))
                obs.create_dataset("gripper_states", data=proprio[:, 7:9])
        f.flush()
        os.fsync(f.id.get_vfd_handle())
    os.replace(tmp, path)
    return path


def read_demos(path: str | os.PathLike, *, limit: int | None = None, keys: tuple[str, ...] | None = None) -> list[Demo]:
    """Read demos written by ``write_demos`` or a LIBERO/robomimic dataset file."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no demonstration file at {path}")
    demos = []
    with h5py.File(path, "r") as f:
        if "data" not in f:
            raise ValueError(f"{path} is not in the robomimic layout: it has no 'data' group")
        data = f["data"]
        ours = json.loads(data.attrs.get("agentic_vla", "{}"))
        problem = json.loads(data.attrs.get("problem_info", "{}"))
        instruction = problem.get("language_instruction", "")
        task_name = ours.get("task_name") or problem.get("problem_name") or path.stem
        object_names = list(ours.get("object_names", []))
        flip = data.attrs.get("macros_image_convention", "opengl") == "opengl"
        names = sorted((k for k in data.keys() if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        for name in names[:limit]:
            group = data[name]
            obs = {}
            for key in group["obs"].keys():
                ours_key = _FROM_LIBERO_KEYS.get(key, key)
                if keys is not None and ours_key not in keys and key not in keys:
                    continue
                value = group["obs"][key][()]
                if ours_key in _IMAGE_KEYS and flip:
                    value = value[:, ::-1].copy()
                obs[ours_key] = value
            if "proprio" not in obs and {"ee_pos", "ee_ori", "gripper_states"} <= set(group["obs"].keys()):
                # A LIBERO dataset: rebuild our proprio vector from its end-effector keys.
                o = group["obs"]
                obs["proprio"] = np.concatenate(
                    [o["ee_pos"][()], _axis_angle_to_quat_xyzw(o["ee_ori"][()]), o["gripper_states"][()]], axis=-1
                ).astype(np.float32)
            for libero_only in ("ee_pos", "ee_ori", "gripper_states"):
                obs.pop(libero_only, None)
            attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in group.attrs.items() if k != "num_samples"}
            demos.append(Demo(
                task_name=task_name,
                instruction=instruction,
                actions=group["actions"][()],
                obs=obs,
                object_names=object_names,
                rewards=group["rewards"][()] if "rewards" in group else None,
                dones=group["dones"][()] if "dones" in group else None,
                states=group["states"][()] if "states" in group else None,
                attrs=attrs,
            ))
    return demos
