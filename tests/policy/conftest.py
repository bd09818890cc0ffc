import numpy as np
import pytest
import torch

from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy, collate

from policy_helpers import NAMES, random_observation

# Two busy cores: more than one torch thread per process is many times slower here.
torch.set_num_threads(1)


@pytest.fixture(scope="session")
def policy() -> TinyVLAPolicy:
    torch.manual_seed(0)
    return TinyVLAPolicy(TinyVLAConfig()).eval()


@pytest.fixture
def batch():
    rng = np.random.default_rng(0)
    counts = [3, 1, 5, 2]
    names = [NAMES[:n] for n in counts]
    observations = [random_observation(rng, n) for n in counts]
    instructions = ["pick up the alphabet soup and place it in the basket", "pick up the milk",
                    "put the black bowl 1 on the plate", "pick up the alphabet soup"]
    suggestions = [None, "move the gripper left toward the milk", None, "close the gripper"]
    return collate(observations, names, instructions, suggestions)
