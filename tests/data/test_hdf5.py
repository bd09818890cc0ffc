"""The robomimic/LIBERO HDF5 layout: our own round trip, and reading a LIBERO-style file."""

import json

import h5py
import numpy as np
import pytest

from agentic_vla.data import Demo, read_demos, write_demos


def _demo(rng, T=12, n_objects=3, images=True, task="libero_object/0"):
    obs = {
        "proprio": rng.normal(size=(T, 9)).astype(np.float32),
        "object_poses": rng.normal(size=(T, n_objects, 14)).astype(np.float32),
    }
    obs["proprio"][:, 3:7] /= np.linalg.norm(obs["proprio"][:, 3:7], axis=1, keepdims=True)
    if images:
        obs["agentview_image"] = rng.integers(0, 255, size=(T, 16, 16, 3), dtype=np.uint8)
        obs["robot0_eye_in_hand_image"] = rng.integers(0, 255, size=(T, 16, 16, 3), dtype=np.uint8)
    return Demo(task_name=task, instruction="pick up the alphabet soup and place it in the basket",
                actions=rng.uniform(-1, 1, size=(T, 7)).astype(np.float32), obs=obs,
                object_names=["alphabet soup", "basket", "milk"][:n_objects],
                states=rng.normal(size=(T, 40)), attrs={"init_state_index": 3})


def test_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(0)
    demos = [_demo(rng, T=12), _demo(rng, T=7)]
    path = write_demos(tmp_path / "demos.hdf5", demos)
    back = read_demos(path)
    assert len(back) == 2
    for a, b in zip(demos, back):
        assert (b.task_name, b.instruction, b.object_names) == (a.task_name, a.instruction, a.object_names)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.states, b.states)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.dones, b.dones)
        assert set(b.obs) == set(a.obs)
        for key in a.obs:
            np.testing.assert_array_equal(a.obs[key], b.obs[key])
        assert b.attrs["init_state_index"] == 3
    assert len(read_demos(path, limit=1)) == 1


def test_layout_is_robomimic_and_libero_compatible(tmp_path):
    rng = np.random.default_rng(1)
    path = write_demos(tmp_path / "d.hdf5", [_demo(rng)])
    with h5py.File(path) as f:
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"].startswith("pick up")
        assert data.attrs["total"] == 12 and data.attrs["num_demos"] == 1
        demo = data["demo_0"]
        assert demo.attrs["num_samples"] == 12
        assert {"actions", "rewards", "dones", "states", "obs"} <= set(demo.keys())
        assert {"ee_pos", "ee_ori", "gripper_states", "agentview_rgb", "eye_in_hand_rgb"} <= set(demo["obs"].keys())
        assert demo["rewards"][-1] == 1.0 and demo["dones"][-1] == 1


def test_reads_a_libero_dataset_file(tmp_path):
    """A file as LIBERO ships them: images upside down, no proprio/object keys, axis-angle ee_ori."""
    rng = np.random.default_rng(2)
    T = 5
    image = rng.integers(0, 255, size=(T, 8, 8, 3), dtype=np.uint8)
    quat = np.array([1.0, 0.0, 0.0, 0.0])  # 180 deg about x (xyzw), the LIBERO start orientation
    path = tmp_path / "libero.hdf5"
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"problem_name": "LIBERO_Tabletop_Manipulation",
                                                 "language_instruction": "open the top drawer of the cabinet"})
        data.attrs["env_args"] = json.dumps({"env_name": "Libero_Tabletop_Manipulation"})
        g = data.create_group("demo_0")
        g.create_dataset("actions", data=rng.uniform(-1, 1, (T, 7)))
        g.create_dataset("rewards", data=np.zeros(T))
        g.create_dataset("dones", data=np.zeros(T, dtype=np.uint8))
        o = g.create_group("obs")
        o.create_dataset("agentview_rgb", data=image)
        o.create_dataset("eye_in_hand_rgb", data=image)
        o.create_dataset("ee_pos", data=np.ones((T, 3)))
        o.create_dataset("ee_ori", data=np.tile([np.pi, 0, 0], (T, 1)))
        o.create_dataset("gripper_states", data=np.full((T, 2), 0.03))
    demo, = read_demos(path)
    assert demo.instruction == "open the top drawer of the cabinet"
    np.testing.assert_array_equal(demo.obs["agentview_image"], image[:, ::-1])
    np.testing.assert_allclose(np.abs(demo.obs["proprio"][:, 3:7]), np.tile(quat, (T, 1)), atol=1e-6)
    np.testing.assert_allclose(demo.obs["proprio"][:, :3], 1.0)


def test_bad_inputs(tmp_path):
    rng = np.random.default_rng(3)
    with pytest.raises(ValueError, match="at least one"):
        write_demos(tmp_path / "x.hdf5", [])
    with pytest.raises(ValueError, match="one task"):
        write_demos(tmp_path / "x.hdf5", [_demo(rng), _demo(rng, task="robosuite/lift")])
    with pytest.raises(FileNotFoundError):
        read_demos(tmp_path / "missing.hdf5")
    with pytest.raises(ValueError, match="shape"):
        Demo("t", "lift the cube", np.zeros((3, 6)), {})


def test_sft_takes_the_branch_segments_of_the_demos_it_uses(tmp_path):
    """Perturbed collection writes counterfactual branches beside the demos; SFT on the first N
    demos must train on those demos' branches only (tasks/sft.py)."""
    from tasks.sft import load_training_demos

    rng = np.random.default_rng(0)
    demos = [_demo(rng, images=False) for _ in range(2)]
    for index, demo in enumerate(demos):
        demo.attrs["init_state_index"] = index
    branches = [_demo(rng, T=8, images=False) for _ in range(3)]
    for parent, branch in zip([0, 1, 1], branches):
        branch.attrs.update(branch_of=parent, source="counterfactual_branch")
    demo_file, branch_file = write_demos(tmp_path / "d.hdf5", demos), write_demos(tmp_path / "b.hdf5", branches)

    one = load_training_demos({"libero_object/0": str(demo_file)}, 1, {"libero_object/0": str(branch_file)})
    assert [d.attrs.get("source") for d in one] == [None, "counterfactual_branch"] and len(one[1]) == 8
    assert len(load_training_demos({"libero_object/0": str(demo_file)}, 2, {"libero_object/0": str(branch_file)})) == 5
    assert len(load_training_demos({"libero_object/0": str(demo_file)}, 2)) == 2
