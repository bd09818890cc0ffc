"""The critic contract: picklable configs, answer validation, the check schedule; the phrase matcher."""

import pickle

import numpy as np
import pytest

from agentic_vla.critics import (
    CriticConfig,
    CriticContext,
    ProgressCritic,
    ProgressMonitor,
    StateProgressCritic,
    check_progress,
    make_critic,
)
from agentic_vla.critics.matching import Candidate, PhraseMatcher, content_words
from agentic_vla.errors import ConfigError
from agentic_vla.subgoals import SubGoal

SUBGOALS = [SubGoal("reach the cube", "reach", "cube"), SubGoal("lift the cube", "lift", "cube")]


class CountingCritic:
    """Observation-only critic: progress grows with the step; records when it was called."""

    name = "counting"
    requires_env = False

    def __init__(self, rate: float = 0.01):
        self.rate, self.calls, self.episodes = rate, [], 0

    def begin_episode(self, context, subgoals):
        self.episodes += 1

    def progress(self, context, subgoals):
        self.calls.append(context.step)
        return np.minimum(1.0, np.full(len(subgoals), self.rate * context.step))


def _context(step: int) -> CriticContext:
    return CriticContext("lift the cube", ("cube",), {"proprio": np.zeros(9, np.float32)}, step)


def test_configs_are_picklable_and_build_critics_by_name_or_import_path():
    config = pickle.loads(pickle.dumps(CriticConfig("state", {"lift_height": 0.05, "use_text_encoder": False})))
    critic = make_critic(config)
    assert isinstance(critic, StateProgressCritic) and isinstance(critic, ProgressCritic)
    assert critic.config.lift_height == 0.05 and critic.requires_env
    assert "stand-in for VLAC" in critic.name
    counting = make_critic(CriticConfig(f"{__name__}:CountingCritic", {"rate": 0.5}))
    assert counting.rate == 0.5


@pytest.mark.parametrize("config, match", [
    (lambda: CriticConfig("vlac"), "unknown critic kind"),
    (lambda: make_critic(CriticConfig("no_such_module:Critic")), "cannot import"),
    (lambda: make_critic(CriticConfig("state", {"reach_tolerence": 0.01})), "unknown state-critic option"),
    (lambda: make_critic(CriticConfig("state", {"done_weight": 1.0})), "done_weight"),
])
def test_bad_critic_configs_are_clear_errors(config, match):
    with pytest.raises(ConfigError, match=match):
        config()


def test_check_progress_rejects_malformed_answers():
    np.testing.assert_array_equal(check_progress([0.0, 1], 2, "x"), [0.0, 1.0])
    for bad, match in [([0.5], "1 progress values for 2"), ([0.5, np.nan], "outside"), ([0.5, 1.2], "outside"),
                       (["high", "low"], "non-numeric")]:
        with pytest.raises(ValueError, match=match):
            check_progress(bad, 2, "x")


def test_state_critic_refuses_a_context_without_the_simulator():
    with pytest.raises(ValueError, match="inside the environment worker"):
        StateProgressCritic(use_text_encoder=False).progress(_context(0), SUBGOALS)


def test_monitor_checks_at_reset_every_interval_and_at_the_end():
    critic = CountingCritic()
    monitor = ProgressMonitor(critic, SUBGOALS, check_interval=16)
    monitor.start(_context(0))
    for step in range(1, 41):
        monitor.after_step(_context(step))
    trace = monitor.finish(_context(40))
    assert critic.episodes == 1 and trace.steps == [0, 16, 32, 40] == critic.calls
    assert trace.array().shape == (4, 2) and trace.critic == "counting"
    monitor.start(_context(0))  # a new episode starts a new trace
    assert monitor.finish(_context(0)).steps == [0]


def test_reported_success_is_checked_off_schedule_and_credits_every_subgoal():
    from agentic_vla.rl.capability import CapabilityTracker
    from agentic_vla.rl.rewards import RewardConfig, compute_rewards

    critic = CountingCritic(rate=0.01)  # 0.21 at step 21: far below the achievement threshold
    monitor = ProgressMonitor(critic, SUBGOALS, check_interval=16)
    monitor.start(_context(0))
    for step in range(1, 22):
        monitor.after_step(_context(step), success=step == 21)
    trace = monitor.finish(_context(21), success=True)  # the engine's end of a successful episode
    assert trace.steps == [0, 16, 21] == critic.calls and trace.success_step == 21
    np.testing.assert_allclose(trace.array()[1], [0.16, 0.16])  # before the success: the critic's own
    np.testing.assert_array_equal(trace.array()[-1], [1.0, 1.0])
    batch = compute_rewards([True], [trace], RewardConfig("ars", success_coef=0.0), CapabilityTracker(SUBGOALS))
    assert batch.achieved[0].all() and batch.rewards[0] == pytest.approx(2.0)

    monitor.start(_context(0))  # an episode that never succeeds keeps the critic's values
    for step in range(1, 22):
        monitor.after_step(_context(step))
    trace = monitor.finish(_context(21))
    assert trace.success_step is None and trace.array()[-1].max() < 0.9


# ---------------------------------------------------------------------- matcher
SCENE = [Candidate("akita_black_bowl_1", ("akita black bowl 1",), preferred=True),
         Candidate("akita_black_bowl_2", ("akita black bowl 2",)),
         Candidate("porcelain_mug_1", ("porcelain mug", "white mug")),
         Candidate("white_yellow_mug_1", ("white yellow mug", "yellow and white mug")),
         Candidate("plate_1", ("plate",)),
         Candidate("plate_right", ("plate right",)),
         Candidate("wooden_cabinet_1", ("wooden cabinet",)),
         Candidate("wooden_cabinet_1_top_region", ("wooden cabinet top drawer",))]


@pytest.mark.parametrize("phrase, key, how", [
    ("the black bowl", "akita_black_bowl_1", "words + goal"),  # two copies: the goal's wins
    ("white mug", "porcelain_mug_1", "exact"),  # an alias, not the other white mug
    ("yellow and white mug", "white_yellow_mug_1", "exact"),
    ("plate", "plate_1", "exact"),  # precision: not the region to its right
    ("right of the plate", "plate_right", "exact"),
    ("top drawer of the cabinet", "wooden_cabinet_1_top_region", "words"),  # recall beats "wooden cabinet"
    ("plates", "plate_1", "exact"),
])
def test_matcher_ranks_by_recall_goal_exactness_and_precision(phrase, key, how):
    match = PhraseMatcher().match(phrase, SCENE)
    assert (match.key, match.how) == (key, how)


def test_matcher_uses_the_encoder_for_ties_and_word_free_phrases_only():
    vectors = {"cup": [1.0, 0.0], "akita black bowl 1": [0.0, 1.0], "akita black bowl 2": [0.0, 1.0],
               "porcelain mug": [0.8, 0.6], "white yellow mug": [0.6, 0.8], "plate": [0.0, 1.0],
               "plate right": [0.0, 1.0], "wooden cabinet": [0.0, 1.0], "wooden cabinet top drawer": [0.0, 1.0],
               "mug": [1.0, 0.0], "coffee cup": [1.0, 0.0], "red mug": [0.6, 0.8], "blue mug": [0.8, 0.6]}
    encode = lambda texts: np.array([vectors[t] for t in texts])  # noqa: E731
    matcher = PhraseMatcher(encode, min_similarity=0.7)
    cup = matcher.match("cup", SCENE)
    assert (cup.key, cup.how) == ("porcelain_mug_1", "encoder") and cup.score == pytest.approx(0.8)
    # "coffee cup" shares "cup" with neither mug: no word overlap, the encoder alone decides; a tie on
    # the words ("mug" in both) is broken by the encoder too.
    mugs = [Candidate("red", ("red mug",)), Candidate("blue", ("blue mug",))]
    assert matcher.match("coffee cup", mugs).key == "blue"
    tie = matcher.match("mug", mugs)
    assert (tie.key, tie.how) == ("blue", "words + encoder")
    vectors["mug"] = [0.6, 0.8]
    assert matcher.match("mug", mugs).key == "red"
    unmatched = PhraseMatcher(lambda texts: np.array([[1.0, 0.0]] + [[0.0, 1.0]] * (len(texts) - 1)))
    assert unmatched.match("purple elephant", SCENE).key is None
    assert PhraseMatcher().match("purple elephant", SCENE).how == "unmatched"  # no encoder, no words


def test_content_words_drop_stop_words_and_fold_plurals():
    assert content_words("Put both the moka pots on the stove") == {"put", "moka", "pot", "stove"}
    assert content_words("the boxes") == {"box"} and content_words("glass") == {"glass"}
