import numpy as np
import pytest
import torch

from agentic_vla.policy import collate

from policy_helpers import NAMES, random_observation


def test_collate_pads_and_masks_different_object_counts(batch):
    assert len(batch) == 4
    assert batch.proprio.shape == (4, 9) and batch.proprio.dtype == torch.float32
    assert batch.object_poses.shape == (4, 5, 14)
    assert batch.object_mask.sum(1).tolist() == [3, 1, 5, 2]
    assert batch.object_names[1] == ["alphabet soup", "", "", "", ""]
    assert torch.all(batch.object_poses[1, 1:] == 0)
    assert batch.suggestions[0] is None and batch.images == {}


def test_select_keeps_rows_aligned(batch):
    sub = batch.select(torch.tensor([2, 0]))
    assert sub.instructions == [batch.instructions[2], batch.instructions[0]]
    assert sub.object_names[0] == batch.object_names[2]
    assert torch.equal(sub.object_poses, batch.object_poses[[2, 0]])
    assert len(batch.select(slice(1, 3))) == 2


def test_collate_keeps_camera_images():
    rng = np.random.default_rng(0)
    observations = []
    for _ in range(2):
        obs = random_observation(rng, 2)
        obs["agentview_image"] = np.zeros((32, 32, 3), dtype=np.uint8)
        observations.append(obs)
    out = collate(observations, [NAMES[:2]] * 2, ["pick up the milk"] * 2)
    assert list(out.images) == ["agentview_image"]
    assert out.images["agentview_image"].shape == (2, 32, 32, 3)


def test_collate_rejects_mismatched_names():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="one name per row"):
        collate([random_observation(rng, 3)], [NAMES[:2]], ["pick up the milk"])
    with pytest.raises(ValueError, match="one of each per observation"):
        collate([random_observation(rng, 2)], [NAMES[:2]], [])


def test_quat_to_rot6_is_the_rotation_matrix_for_any_norm_and_sign_and_identity_for_padding():
    import numpy as np
    from robosuite.utils import transform_utils as T

    from agentic_vla.policy.modeling_tiny_vla import quat_to_rot6

    quats = torch.randn(32, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    for q in quats:
        matrix = T.quat2mat((q / q.norm()).numpy())  # robosuite's quaternions are xyzw too
        expected = np.concatenate([matrix[:, 0], matrix[:, 1]])
        for scaled in (q, -q, 3.0 * q):
            assert np.allclose(quat_to_rot6(scaled).numpy(), expected, atol=1e-12)
    assert quat_to_rot6(torch.zeros(2, 4)).tolist() == [[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]] * 2
