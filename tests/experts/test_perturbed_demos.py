"""Perturbed expert demos (detours, DART noise) are real expert episodes that still succeed, their
relabelled suggestions name the motion that was recorded, training counts a detour only with its
suggestion, and the suggestion-following benchmark runs end to end on a tiny policy."""

import json

import numpy as np
import pytest
import torch

from agentic_vla.critics.exploration import direction_from_text
from agentic_vla.data import read_demos, write_demos
from agentic_vla.data.demo import Demo
from agentic_vla.errors import ConfigError
from agentic_vla.experts import expert_for
from agentic_vla.experts.perturb import (
    DIRECTIONS,
    Detour,
    PerturbationConfig,
    PerturbedExpert,
    demo_detours,
    perturbed_demo,
    run_perturbed_episode,
)
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.policy import training
from agentic_vla.policy.relabel import detour_mask, hindsight_suggestions
from agentic_vla.policy.training import TrainConfig, train_supervised
from tests.critics.scenes import OPEN, lift  # noqa: F401 (lift: a fixture)

# Many detours, so that four short Lift episodes hold several of them.
BUSY = PerturbationConfig(detour_rate=0.1, start_detour=1.0, max_detours=4)


@pytest.mark.parametrize("bad, match", [
    ({"detour_rate": 1.5}, "detour_rate"),
    ({"detour_steps": (5, 2)}, "detour_steps"),
    ({"detour_speed": (0.0, 0.5)}, "detour_speed"),
    ({"directions": ("sideways",)}, "directions"),
    ({"action_noise": -0.1}, "action_noise"),
    ({"max_detours": -1}, "max_detours"),
])
def test_bad_perturbation_settings_say_what_to_change(bad, match):
    with pytest.raises(ConfigError, match=match):
        PerturbationConfig(**bad)
    with pytest.raises(ConfigError, match="Unknown PerturbationConfig field"):
        PerturbationConfig.from_dict({"detour_probability": 0.1})


def test_settings_round_trip_and_name_their_files():
    config = PerturbationConfig(detour_rate=0.1, detour_steps=[4, 8])
    assert PerturbationConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert config.tag == PerturbationConfig.from_dict(config.to_dict()).tag != PerturbationConfig().tag


@pytest.fixture(scope="module")
def perturbed_lift(lift):
    """Four perturbed Lift episodes from placement seeds 0..3: (episode, detours, config) each."""
    runs = []
    for seed in range(4):
        expert = PerturbedExpert(expert_for("robosuite/lift"), BUSY, seed=seed)
        runs.append(run_perturbed_episode(lift, expert, init_state_index=seed))
    return runs


def test_perturbed_lift_episodes_still_succeed_and_detour_for_real(perturbed_lift):
    """The stated rate: at least 3 of 4 perturbed Lift episodes succeed by the env's own check
    (all 8 did when the defaults were tuned); each detour's recorded actions are pure motion along
    its axis and the gripper really moved that way (measured from the observations)."""
    successes = [episode.success for episode, _ in perturbed_lift]
    assert sum(successes) >= 3, successes
    detours = [(episode, d) for episode, ds in perturbed_lift for d in ds]
    assert len(detours) >= 4 and all(ds and ds[0].start == 0 for _, ds in perturbed_lift)  # start_detour=1
    for episode, d in detours:
        unit = np.asarray(DIRECTIONS[d.direction])
        actions = np.stack(episode.actions[d.start:d.stop])
        np.testing.assert_allclose(actions[:, :3] - np.outer(actions[:, :3] @ unit, unit), 0, atol=1e-6)
        assert np.all(actions[:, :3] @ unit >= BUSY.detour_speed[0] - 1e-6)
        assert len(set(actions[:, 6])) == 1  # the gripper command is held through a detour
        assert all(p == f"detour {d.direction}" for p in episode.phases[d.start:d.stop])
        if d.steps >= 6 and d.stop < episode.steps:
            moved = episode.obs[d.stop]["proprio"][:3] - episode.obs[d.start]["proprio"][:3]
            assert moved @ unit > 0.02, (d, moved)  # >= 6 steps at >= 0.5: several centimetres


def test_perturbed_demos_round_trip_through_hdf5_with_their_detours(perturbed_lift, tmp_path):
    kept = [perturbed_demo(e, ds, BUSY) for e, ds in perturbed_lift if e.success]
    path = write_demos(tmp_path / "lift.hdf5", kept)
    loaded = read_demos(path)
    for before, after in zip(kept, loaded):
        assert demo_detours(after) == demo_detours(before) and demo_detours(after)
        assert PerturbationConfig.from_dict(json.loads(after.attrs["perturbation"])) == BUSY
        np.testing.assert_array_equal(after.actions, before.actions)


def test_relabelled_suggestions_match_the_recorded_motion(perturbed_lift):
    """Inside a detour, the suggestion names the detour's direction and the recorded action moves
    that way; elsewhere a directional suggestion agrees with the recorded motion up to the next
    detour (the window relabelling describes)."""
    demos = [perturbed_demo(e, ds, BUSY) for e, ds in perturbed_lift if e.success]
    texts = hindsight_suggestions(demos, horizon=8)
    row, checked = 0, 0
    for demo in demos:
        detours = demo_detours(demo)
        for t in range(len(demo)):
            text = texts[row + t]
            inside = next((d for d in detours if d.start <= t < d.stop), None)
            if inside is not None:
                hint = direction_from_text(text)
                np.testing.assert_allclose(hint[:3], DIRECTIONS[inside.direction])
                assert demo.actions[t, :3] @ hint[:3] > 0
                checked += 1
            elif text is not None and np.any(direction_from_text(text)[:3]):  # grip phrases name no motion
                stop = min([t + 8] + [d.start for d in detours if d.start > t])
                assert demo.actions[t:stop, :3].sum(axis=0) @ direction_from_text(text)[:3] > 0, (t, text)
        row += len(demo)
    assert checked >= 20


def test_dart_noise_executes_a_noisy_action_and_records_the_experts(lift):
    config = PerturbationConfig(detour_rate=0.0, start_detour=0.0, action_noise=0.3)
    expert = PerturbedExpert(expert_for("robosuite/lift"), config, seed=1)
    obs, _ = lift.reset(init_state_index=5)
    expert.reset(lift, obs)
    differences = []
    for _ in range(6):
        executed = expert.act(lift, obs)
        differences.append(executed - expert.label)
        obs, *_ = lift.step(executed)
    differences = np.stack(differences)
    assert np.abs(differences[:, :3]).mean() > 0.05  # noise on the translation that ran
    np.testing.assert_array_equal(differences[:, 3:], 0)  # rotation and gripper are the expert's
    assert expert.detours == []


def _detour_demo() -> Demo:
    T = 12
    actions = np.zeros((T, 7))
    actions[:, 0] = 0.5  # the expert moves forward ...
    actions[3:7, :3] = [0.0, -0.6, 0.0]  # ... with a detour to the right at steps 3-6
    actions[:, 6] = OPEN
    proprio = np.zeros((T, 9), np.float32)
    proprio[:, 0] = np.arange(T)  # the step, so that a training sample's row can be read back
    obs = {"proprio": proprio, "object_poses": np.zeros((T, 1, 14), np.float32)}
    return Demo("robosuite/lift", "lift the cube", actions, obs, ["cube"],
                attrs={"detours": json.dumps([[3, 4, "right"]])})


def test_detour_steps_are_labelled_with_their_direction_and_masked_elsewhere():
    demo = _detour_demo()
    texts = hindsight_suggestions([demo], horizon=4)
    assert texts[3:7] == ["move the gripper right toward the cube"] * 4
    assert texts[0] == texts[2] == texts[7] == "move the gripper forward toward the cube"  # stops at the detour
    inside, own = detour_mask([demo], horizon=4)
    assert inside.shape == own.shape == (12, 4)
    assert inside[0].tolist() == [False, False, False, True] and not own[0].any()  # step 3 is the detour's
    assert inside[4].tolist() == [True, True, True, False] and own[4].tolist() == [True, True, True, False]
    assert not inside[7:].any()
    plain = Demo("robosuite/lift", "lift the cube", demo.actions, demo.obs, ["cube"])
    assert not detour_mask([plain], 4)[0].any()


def test_training_counts_a_detour_only_for_samples_inside_it_that_carry_its_suggestion(monkeypatch):
    seen = []
    real_loss = training.bc_loss

    def spy(policy, batch, targets, valid, **kwargs):
        seen.append((batch.proprio[:, 0].round().long().tolist(), list(batch.suggestions), valid.clone()))
        return real_loss(policy, batch, targets, valid, **kwargs)

    monkeypatch.setattr(training, "bc_loss", spy)
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig(chunk_size=4, n_action_steps=4, d_model=32, ff_dim=64))
    demo = _detour_demo()
    inside, own = detour_mask([demo], 4)
    in_demo = (torch.arange(12)[:, None] + torch.arange(4)[None, :]) < 12
    train_supervised(policy, [demo], TrainConfig(steps=4, batch_size=64, warmup_steps=1, suggestion_fraction=0.5,
                                                 position_noise=0.0), progress=False)
    cases = set()
    for rows, suggestions, valid in seen:
        for r, s, v in zip(rows, suggestions, valid):
            expected = in_demo[r] & ~(inside[r] & ~(own[r] & (s is not None)))
            assert v.tolist() == expected.tolist(), (r, s)
            if inside[r].any():
                cases.add((bool(own[r].any()), s is not None))
    assert {(True, True), (True, False), (False, True)} <= cases  # each branch of the rule was exercised


def test_suggestion_benchmark_runs_on_a_tiny_untrained_policy_and_returns_every_field():
    """Shape and bookkeeping only: an untrained policy's effect size means nothing."""
    from ops.bench.suggestion_direction import CONDITIONS, METRICS, SUGGESTED_DIRECTIONS, measure_suggestion_following

    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig(d_model=32, ff_dim=64, n_layers=1)).train()
    result = measure_suggestion_following(policy, ["robosuite/lift"], n_states=2, rollout_steps=(8,))
    task = result["tasks"]["robosuite/lift"]
    assert task["init_states"] == [100000, 100001]  # held out: demos use seeds from 0
    assert task["n_states"] == {"initial": 2, "rollout": 2}
    assert task["examples"]["left"] == "move the gripper left toward the cube"
    assert task["examples"]["up"] == "raise the gripper above the cube"
    summaries = [(result["all"], 4), (task["all"], 4), (task["by_source"]["initial"], 2),
                 (task["by_source"]["rollout"], 2)]
    for summary, n_states in summaries:
        assert set(summary["per_direction"]) == set(SUGGESTED_DIRECTIONS)
        for per in summary["per_direction"].values():
            assert set(per) == set(CONDITIONS)
            for condition, m in per.items():
                assert set(m) == {*METRICS, "n"} and 0 <= m["follow_first"] <= 1 and 0 <= m["follow_chunk"] <= 1
                assert m["n"] == n_states * (4 if condition == "orthogonal" else 1)  # 4 perpendicular phrases
        overall = summary["overall"]
        assert set(overall) == {*CONDITIONS, "gain"}
        assert overall["gain"]["follow_first"] == pytest.approx(
            overall["suggested"]["follow_first"] - overall["instruction_only"]["follow_first"])
        # Without a suggestion the action is the same whichever direction is scored: opposite
        # directions split the first actions between them (exactly, unless a projection is 0).
        assert overall["instruction_only"]["follow_first"] <= 0.5 + 1e-9
    assert policy.training  # measured in eval mode, then left as it was
    with pytest.raises(ValueError, match="suggestions"):
        measure_suggestion_following(policy, ["robosuite/lift"], suggestions=("sideways",))


def test_counterfactual_branches_leave_one_state_along_every_direction(lift, perturbed_lift):
    """Each branch starts from the recorded state exactly and really moves its own way (the
    controller is refreshed after the restore: without that, every branch drifted the same way)."""
    from agentic_vla.experts.perturb import counterfactual_branches

    episode = next(e for e, _ in perturbed_lift if e.success)
    config = PerturbationConfig(branches=1, branch_steps=6)
    segments = counterfactual_branches(lift, episode, config, np.random.default_rng(0))
    far = 0
    assert [demo_detours(s)[0].direction for s in segments] == list(DIRECTIONS)
    for segment in segments:
        t, unit = segment.attrs["branch_step"], np.asarray(DIRECTIONS[demo_detours(segment)[0].direction])
        np.testing.assert_allclose(segment.obs["proprio"][0], episode.obs[t]["proprio"], atol=1e-5)
        assert demo_detours(segment) == [Detour(0, len(segment), demo_detours(segment)[0].direction)]
        moved = segment.obs["proprio"][-1, :3] - segment.obs["proprio"][0, :3]
        # Mostly along its own axis (the table or the cube can slow a descent: > 5 mm in 5 steps).
        assert moved @ unit > 0.005 and np.linalg.norm(moved - (moved @ unit) * unit) < moved @ unit, moved
        far += bool(moved @ unit > 0.02)
    assert far >= 4  # free directions cover centimetres
    texts = hindsight_suggestions(segments, horizon=8)
    row = 0
    for segment in segments:
        hint = direction_from_text(texts[row])
        np.testing.assert_allclose(hint[:3], DIRECTIONS[demo_detours(segment)[0].direction])
        row += len(segment)
    assert detour_mask(segments, 8)[1][:, 0].all()  # every row is inside its own detour


def test_collect_writes_perturbed_demos_and_their_branches_apart(tmp_path):
    from tasks.collect import collect_demos

    config = PerturbationConfig(branches=1, branch_steps=4)
    report = collect_demos("robosuite/lift", 1, tmp_path, workers=1, progress=False, perturbation=config.to_dict())
    assert report.path.endswith(f"robosuite__lift-perturbed-{config.tag}.hdf5") and report.kept == 1
    demo, = read_demos(report.path)
    assert demo.attrs["source"] == "perturbed_scripted_expert" and demo.rewards[-1] == 1.0
    segments = read_demos(report.branches_path)
    assert report.branches == len(segments) == len(DIRECTIONS)
    assert all(s.attrs["source"] == "counterfactual_branch" and len(s) == 4 for s in segments)
    plain = collect_demos("robosuite/lift", 1, tmp_path, workers=1, progress=False)
    assert plain.path != report.path and plain.branches_path is None


def test_single_worker_collection_runs_in_process_and_keeps_errors_for_result():
    """One worker needs no spawned pool; an episode's error still surfaces where a pool's would."""
    from tasks.collect import _InProcess

    with _InProcess() as pool:
        ok, bad = pool.submit(divmod, 7, 2), pool.submit(divmod, 1, 0)
    assert ok.result() == (3, 1)
    with pytest.raises(ZeroDivisionError):
        bad.result()
