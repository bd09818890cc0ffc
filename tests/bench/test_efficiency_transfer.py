"""The main job's setting under Table 4's criterion: the arms it runs and how it scores them."""

from __future__ import annotations

from pathlib import Path

from ops.bench.efficiency_transfer import arm_config, demo_config, payload_for
from ops.bench.protocols.efficiency import markdown


def _base(tmp_path) -> str:
    from agentic_vla.policy import TinyVLAConfig, make_policy

    base = str(tmp_path / "base")
    make_policy(TinyVLAConfig()).save(base)
    return base


def test_arms_are_the_demos_adapt_stage_and_binary_grpo_without_lge_or_memory(tmp_path):
    base = _base(tmp_path)
    demo = demo_config(0, tmp_path, quick=True)
    full = arm_config(demo, "full", base, tmp_path / "seed0" / "full")
    binary = arm_config(demo, "binary", base, tmp_path / "seed0" / "binary")
    assert full.reward.kind == "ars" and full.explorer is not None and full.use_memory
    assert binary.reward.kind == "binary" and binary.explorer is None and not binary.use_memory
    for config in (full, binary):  # both from the same base, groups and evaluation; the base is evaluated apart
        assert not config.eval_before and config.base_checkpoint == base and config.task == demo.task
        assert (config.iterations, config.grpo, config.train_states) == (demo.iterations, demo.grpo_config(),
                                                                          demo.train_states)
    assert Path(full.memory) != Path(binary.memory)


def _run(arm: str, seed: int, reached: int | None) -> dict:
    return {"arm": arm, "seed": seed, "task": "libero_object/4", "base_success": 0.2, "target": 0.6,
            "iterations_to_target": reached, "greedy_curve": [(5, 0.3), (10, 0.7)], "success_after": 0.7,
            "lge": "off: base not trained to follow suggestions", "warm_started": False, "curve": [0.1, 0.5]}


def test_payload_reads_as_the_efficiency_protocols_with_censored_runs_kept(tmp_path):
    demo = demo_config(0, tmp_path)
    runs = [_run("binary", 0, 10), _run("full", 0, 5), _run("binary", 1, None), _run("full", 1, 5)]
    payload = payload_for(runs, ["binary", "full"], demo)
    rows = {r["arm"]: r for r in payload["rows"]}
    assert rows["binary"]["reached"] == {"runs": 1, "of": 2} and rows["full"]["reached"] == {"runs": 2, "of": 2}
    # binary censored on one seed: no exact ratio, and none is invented
    assert rows["full"]["ratio_vs_binary"] == {"value": None, "bound": "unknown"}
    assert rows["full"]["rollouts_to_target"]["values"] == [5 * demo.batch_size, 5 * demo.batch_size]
    assert payload["budget_rollouts"] == demo.iterations * demo.batch_size
    table = markdown(payload)
    assert "> 20 (not reached)" not in table and "(1 run(s) > 20)" in table

    exact = payload_for([_run("binary", 0, 10), _run("full", 0, 5)], ["binary", "full"], demo)
    assert {r["arm"]: r for r in exact["rows"]}["full"]["ratio_vs_binary"] == {"value": 2.0, "bound": "exact"}


def test_grpo_overrides_reach_every_arm_and_unknown_fields_are_refused(tmp_path):
    import pytest

    from ops.bench.efficiency_transfer import parse_grpo

    base = _base(tmp_path)
    demo = demo_config(0, tmp_path, quick=True)
    grpo = parse_grpo(["adv_std_floor=0.35", "target_kl=null", "loss_aggregation=token"])
    assert grpo == {"adv_std_floor": 0.35, "target_kl": None, "loss_aggregation": "token"}
    for arm in ("full", "binary"):
        config = arm_config(demo, arm, base, tmp_path / arm, grpo)
        assert (config.grpo.adv_std_floor, config.grpo.target_kl) == (0.35, None)
        assert config.grpo.temperature == demo.grpo_config().temperature  # the rest stays the demo's
    with pytest.raises(SystemExit, match="adv_std_floor"):
        parse_grpo(["adv_floor=0.35"])


def test_reward_overrides_reach_the_full_arm_only(tmp_path):
    import pytest

    from ops.bench.efficiency_transfer import parse_reward

    base = _base(tmp_path)
    demo = demo_config(0, tmp_path, quick=True)
    reward = parse_reward(["kind=uniform"])
    assert arm_config(demo, "full", base, tmp_path / "full", reward=reward).reward.kind == "uniform"
    assert arm_config(demo, "binary", base, tmp_path / "binary", reward=reward).reward.kind == "binary"
    with pytest.raises(SystemExit, match="--reward takes FIELD=VALUE"):
        parse_reward(["weights=uniform"])
