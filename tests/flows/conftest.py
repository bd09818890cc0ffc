import pytest


@pytest.fixture(scope="module")
def base_checkpoint(tmp_path_factory):
    """A freshly initialised TinyVLA: the flows need a checkpoint, not a trained one."""
    import torch

    from agentic_vla.policy import TinyVLAConfig, make_policy

    torch.manual_seed(0)
    directory = tmp_path_factory.mktemp("base") / "policy"
    make_policy(TinyVLAConfig()).save(directory)
    return str(directory)
