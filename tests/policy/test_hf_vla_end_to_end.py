"""``sft`` -> ``adapt`` -> memory insertion with the ``hf_vla`` backend on robosuite/lift in camera
mode: a tiny random Llava, real flows under Prefect's test server, a real SQLite memory."""

import json
import pytest

# The hf extra (ops/setup.sh installs it): no skip, so that CI cannot pass without running these.
import peft  # noqa: F401


@pytest.mark.integration
def test_sft_adapt_and_memory_insertion_in_camera_mode(prefect_harness, tmp_path):
    import torch
    from safetensors.torch import load_file

    from agentic_vla.policy.hf.tiny import build_tiny_llava
    from agentic_vla.policy.training import TrainConfig
    from agentic_vla.rl.rewards import RewardConfig
    from agentic_vla.rl.update import GRPOConfig
    from flows.adapt import adapt_flow
    from flows.adapt_config import AdaptRunConfig
    from flows.config import SFTRunConfig
    from flows.sft import sft_flow
    from memory_store import MemoryStore

    base = build_tiny_llava(tmp_path / "base")
    policy = {"type": "hf_vla", "base_path": str(base), "lora_rank": 4, "decoding": "parallel",
              "chunk_size": 4, "n_action_steps": 4}
    sft = sft_flow(SFTRunConfig(tasks=["robosuite/lift"], demos_per_task=1, seeds=[0], run_dir=str(tmp_path / "sft"),
                                data_dir=str(tmp_path / "demos"), obs_mode="camera", image_size=32, policy=policy,
                                train=TrainConfig(steps=4, batch_size=4, log_every=2, warmup_steps=1),
                                collect_workers=1))
    checkpoint = sft["checkpoints"][0]
    sft_adapters = load_file(f"{checkpoint}/adapter.safetensors")
    assert sft_adapters and all("lora_" in name for name in sft_adapters)
    assert any(float(t.abs().max()) > 0 for name, t in sft_adapters.items() if "lora_B" in name)  # SFT moved them

    memory = tmp_path / "memory"
    result = adapt_flow(AdaptRunConfig(
        task="robosuite/lift", base_checkpoint=checkpoint, run_dir=str(tmp_path / "adapt"), memory=str(memory),
        # 8 steps never lift: keep the all-fail group so that the dense reward still updates the adapters.
        iterations=1, grpo=GRPOConfig(group_size=2, batch_size=2, epochs=1, lr=1e-3, all_fail_groups="keep"),
        reward=RewardConfig(kind="ars"),
        explorer=None, eval_episodes=1, eval_before=False, insert_threshold=0.0, workers=0, max_steps=8,
        obs_mode="camera", image_size=32))
    assert json.loads((tmp_path / "adapt" / "adapt_config.json").read_text())["obs_mode"] == "camera"
    adapted = load_file(str(tmp_path / "adapt" / "iterations" / "0001" / "policy" / "adapter.safetensors"))
    assert set(adapted) == set(sft_adapters)
    assert any(not torch.equal(adapted[n], sft_adapters[n]) for n in adapted)  # GRPO changed the adapters

    with MemoryStore(memory) as store:
        entry, = store.query()
        stored = store.load_state_dict(entry.id)
    assert entry.id == result["memory_entry"]
    assert set(stored) == set(adapted) and all(torch.equal(stored[n], adapted[n]) for n in stored)
