"""The learned progress critic, trained on real scripted-expert demos of robosuite/lift (collected
here, 5 episodes, written and read back through the robomimic HDF5 layer): labels from gripper
events, progress rising on a held-out demo, displaced objects scored lower, save/load, corrupt
folders, and a real RolloutEngine episode in a spawned worker."""

import json
import logging

import numpy as np
import pytest
import torch

from agentic_vla.critics import (CriticConfig, CriticContext, ProgressMonitor, make_critic)
from agentic_vla.critics.learned_progress import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    LearnedCriticConfig,
    LearnedProgressCritic,
    progress_labels,
    segment_boundaries,
    train_progress_critic,
)
from agentic_vla.data import Demo, read_demos, write_demos
from agentic_vla.decomposers import parse_instruction
from agentic_vla.envs import EnvConfig, make_env
from agentic_vla.errors import ConfigError
from agentic_vla.experts import expert_for, run_expert_episode

TASK = "robosuite/lift"
SUBGOALS = parse_instruction("lift the cube")  # reach, grasp, lift
CONFIG = LearnedCriticConfig(train_steps=800, hidden=64)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    env = make_env(TASK, EnvConfig())
    try:
        episodes = [run_expert_episode(env, expert_for(TASK), i, record=True) for i in range(5)]
    finally:
        env.close()
    assert all(e.success for e in episodes)
    path = write_demos(tmp_path_factory.mktemp("demos") / "lift.hdf5", [e.to_demo() for e in episodes])
    demos = read_demos(path)
    demos_path[:] = [path]
    return demos


demos_path: list = []  # where the demos fixture wrote its HDF5 file (for the CLI test)


@pytest.fixture(scope="module")
def critic(demos):
    return train_progress_critic(demos[:4], CONFIG)


def _context(demo: Demo, t: int, env=None) -> CriticContext:
    return CriticContext(demo.instruction, tuple(demo.object_names), {k: v[t] for k, v in demo.obs.items()}, t, env)


def _scores(critic, demo: Demo) -> np.ndarray:
    critic.begin_episode(_context(demo, 0), SUBGOALS)
    return np.stack([critic.progress(_context(demo, t), SUBGOALS) for t in range(len(demo))])


def test_labels_follow_the_demonstrated_gripper_events(demos):
    for demo in demos:
        reach, grasp, lift = segment_boundaries(demo, SUBGOALS)
        grip = demo.actions[:, 6]
        close = int(np.flatnonzero(grip > 0)[0])
        assert reach == close  # the gripper starts closing where the reach ends
        gap = demo.obs["proprio"][:, 7] - demo.obs["proprio"][:, 8]
        assert close < grasp < lift == len(demo) - 1
        assert gap[grasp] < gap[close] - 0.02  # the fingers have closed on the cube by then
        labels = progress_labels(len(demo), [reach, grasp, lift])
        assert labels[0].tolist() == [0.0, 0.0, 0.0] and labels[-1].tolist() == [1.0, 1.0, 1.0]
        assert np.all(np.diff(labels, axis=0) >= 0)  # time progress never goes back
        assert labels[reach, 1] == 0.0 and labels[grasp, 1] == 1.0 and labels[grasp, 2] == 0.0


def test_held_out_progress_rises_and_ends_above_its_start(critic, demos):
    held_out = demos[4]
    scores = _scores(critic, held_out)
    assert scores.shape == (len(held_out), 3) and scores.min() >= 0.0 and scores.max() <= 1.0
    total = scores.sum(axis=1)
    rank = lambda a: np.argsort(np.argsort(a))  # noqa: E731
    spearman = np.corrcoef(rank(total), np.arange(len(total)))[0, 1]
    assert spearman > 0.85, total.round(2)
    assert np.all(scores[-1] > scores[0] + 0.4), (scores[0], scores[-1])  # each sub-goal: done vs not started
    assert scores[0].max() < 0.3 and scores[-1].min() > 0.5
    labels = progress_labels(len(held_out), segment_boundaries(held_out, SUBGOALS))
    assert np.abs(scores - labels).mean() < 0.15  # close to the demo's own time-progress labels


def test_a_displaced_cube_is_not_progress(critic, demos):
    """The negatives at work: the arm in its final (lifted, closed) pose, but the cube 15 cm away."""
    demo = demos[4]
    t = len(demo) - 1
    done = _scores(critic, demo)[t]
    moved = {k: v[t].copy() for k, v in demo.obs.items()}
    offset = np.array([0.0, 0.15, 0.0], np.float32)
    moved["object_poses"][0, 0:3] += offset
    moved["object_poses"][0, 7:10] += offset
    context = CriticContext(demo.instruction, tuple(demo.object_names), moved, t)
    displaced = critic.progress(context, SUBGOALS)
    assert displaced[1] < done[1] - 0.4 and displaced[2] < done[2] - 0.4, (done, displaced)


def test_save_load_round_trip_and_the_critic_kind(critic, demos, tmp_path):
    critic.save(tmp_path / "critic")
    assert sorted(p.name for p in (tmp_path / "critic").iterdir()) == [CONFIG_FILE, WEIGHTS_FILE]
    meta = json.loads((tmp_path / "critic" / CONFIG_FILE).read_text())
    assert meta["config"]["hidden"] == 64 and meta["training"]["n_demos"] == 4 and meta["training"]["n_negatives"] > 0
    loaded = make_critic(CriticConfig("learned", {"path": str(tmp_path / "critic")}))
    assert isinstance(loaded, LearnedProgressCritic) and loaded.requires_env is False
    assert loaded.name == "learned (demo-trained, observations only)"
    np.testing.assert_allclose(_scores(loaded, demos[4]), _scores(critic, demos[4]), atol=1e-6)


def test_missing_or_corrupt_folders_are_clear_errors(critic, tmp_path):
    with pytest.raises(ConfigError, match="unknown learned-critic option"):
        make_critic(CriticConfig("learned", {"pth": str(tmp_path)}))
    with pytest.raises(ConfigError, match="does not exist"):
        make_critic(CriticConfig("learned", {"path": str(tmp_path / "nowhere")}))
    good = critic.save(tmp_path / "good")
    for name, damage, match in [
        (WEIGHTS_FILE, b"\x00garbage, not safetensors", "cannot be read"),
        (CONFIG_FILE, b"{not json", "corrupt"),
        (CONFIG_FILE, json.dumps({"config": {"hidden": 64}}).encode(), "corrupt"),
    ]:
        bad = tmp_path / f"bad-{name}-{len(damage)}"
        bad.mkdir()
        for f in good.iterdir():
            (bad / f.name).write_bytes(f.read_bytes())
        (bad / name).write_bytes(damage)
        with pytest.raises(ConfigError, match=match):
            LearnedProgressCritic(path=bad)
    (tmp_path / "bad-hidden").mkdir()
    meta = json.loads((good / CONFIG_FILE).read_text())
    meta["config"]["hidden"] = 32  # weights of a 64-unit model under a 32-unit config
    (tmp_path / "bad-hidden" / CONFIG_FILE).write_text(json.dumps(meta))
    (tmp_path / "bad-hidden" / WEIGHTS_FILE).write_bytes((good / WEIGHTS_FILE).read_bytes())
    with pytest.raises(ConfigError, match="do not fit"):
        LearnedProgressCritic(path=tmp_path / "bad-hidden")
    (tmp_path / "only-config").mkdir()
    (tmp_path / "only-config" / CONFIG_FILE).write_text("{}")
    with pytest.raises(ConfigError, match="no model.safetensors"):
        LearnedProgressCritic(path=tmp_path / "only-config")


def test_bad_training_inputs_are_clear_errors(demos):
    with pytest.raises(ConfigError, match="negative_fraction"):
        LearnedCriticConfig(negative_fraction=-1)
    camera_only = Demo(TASK, "lift the cube", demos[0].actions, {}, ["cube"])
    with pytest.raises(ConfigError, match="low-dim"):
        train_progress_critic([camera_only], CONFIG)
    with pytest.raises(ConfigError, match="at least one"):
        train_progress_critic([], CONFIG)


def test_monitor_runs_it_without_the_simulator_and_warns_on_unknown_objects(critic, demos, caplog):
    demo = demos[4]
    monitor = ProgressMonitor(critic, SUBGOALS, check_interval=16)
    monitor.start(_context(demo, 0))  # env=None: observations only
    for t in range(1, len(demo)):
        monitor.after_step(_context(demo, t))
    trace = monitor.finish(_context(demo, len(demo) - 1))
    assert trace.steps == [0, 16, 32, len(demo) - 1] and trace.critic == critic.name
    assert trace.array()[-1].mean() > trace.array()[0].mean() + 0.5
    with caplog.at_level(logging.WARNING, logger="agentic_vla.critics"):
        other = parse_instruction("lift the teapot")
        critic.begin_episode(_context(demo, 0), other)
        assert critic.progress(_context(demo, 0), other).shape == (3,)
    assert "no object of the scene (cube) matches 'teapot'" in caplog.text


def test_a_real_rollout_worker_builds_it_from_its_config(critic, tmp_path):
    from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
    from agentic_vla.rollout import EpisodeRequest, RolloutEngine

    path = critic.save(tmp_path / "critic")
    torch.manual_seed(0)
    policy = TinyVLAPolicy(TinyVLAConfig()).eval()
    config = CriticConfig("learned", {"path": str(path)})
    with RolloutEngine(policy, EnvConfig(max_steps=16), workers=1, seed=0, critic=config) as engine:
        (episode,) = engine.run([EpisodeRequest(TASK, init_state_index=7, subgoals=SUBGOALS)])
    trace = episode.progress
    assert trace.critic == "learned (demo-trained, observations only)"
    assert trace.steps == [0, 16] and trace.array().shape == (2, 3)
    assert np.all((trace.array() >= 0) & (trace.array() <= 1))


def test_cli_trains_saves_and_scores(demos, tmp_path, capsys):
    from agentic_vla.cli import main

    out = tmp_path / "cli-critic"
    assert main(["critic", "train", "--demos", str(demos_path[0]), "--held-out", "1", "--steps", "300",
                 "--hidden", "32", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    report = json.loads(text[:text.index("\nlearned critic trained on")])
    assert report["n_demos"] == 4 and report["held_out"]["n_demos"] == 1
    assert 0 <= report["held_out"]["mean_abs_error_vs_time_labels"] < 0.3
    assert LearnedProgressCritic(path=out).config.hidden == 32
    assert main(["critic", "score", "--critic", str(out), "--demos", str(demos_path[0]), "--demo", "4"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "reach the cube" in lines[1] and lines[2].split()[0] == "0"
    assert main(["critic", "score", "--critic", str(tmp_path / "none"), "--demos", str(demos_path[0])]) == 2
    assert "no learned critic at" in capsys.readouterr().err
