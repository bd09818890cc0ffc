"""LGE's gate for a base not trained to follow suggestions (``tasks.explore.lge_explorer`` and
``ExplorationConfig.untrained_base``), on real TinyVLAs built with and without the flag. The
trained-checkpoint versions of these checks are in tests/critics/test_lge_gating.py (integration)."""

import zlib

import numpy as np
import pytest

from agentic_vla.critics.exploration import ExplorationConfig
from agentic_vla.errors import ConfigError
from agentic_vla.policy import TinyVLAConfig, TinyVLAPolicy
from agentic_vla.policy.protocol import follows_suggestions
from tasks.explore import LGE_ALLOWED, LGE_NONE, LGE_ON, LGE_UNTRAINED, lge_explorer


class HashTextEncoder:
    """Fixed unit vectors per string: the gate reads a config flag, not language, and MiniLM costs seconds."""

    name = "hash-test"

    def encode(self, texts: list[str]) -> np.ndarray:
        rows = [np.random.default_rng(zlib.crc32(t.encode())).normal(size=8) for t in texts]
        return np.stack([r / np.linalg.norm(r) for r in rows]).astype(np.float32)


def tiny(trained_with_suggestions: bool) -> TinyVLAPolicy:
    config = TinyVLAConfig(d_model=16, n_heads=2, n_layers=1, ff_dim=32, text_dim=8, max_objects=2,
                           text_encoder=HashTextEncoder.name, trained_with_suggestions=trained_with_suggestions)
    return TinyVLAPolicy(config, text_encoder=HashTextEncoder())


@pytest.fixture(scope="module")
def plain():
    return tiny(False)


@pytest.fixture(scope="module")
def taught():
    return tiny(True)


def test_the_flag_is_what_follows_suggestions_reads(plain, taught):
    assert not follows_suggestions(plain) and follows_suggestions(taught)


def test_an_untrained_base_runs_without_lge_by_default(plain):
    explorer = ExplorationConfig()
    assert explorer.untrained_base == "disable"
    assert lge_explorer(plain, explorer) == (None, LGE_UNTRAINED)


def test_refuse_and_allow_on_an_untrained_base(plain):
    with pytest.raises(ConfigError, match="--no-lge"):
        lge_explorer(plain, ExplorationConfig(untrained_base="refuse"))
    allow = ExplorationConfig(untrained_base="allow")
    assert lge_explorer(plain, allow) == (allow, LGE_ALLOWED)
    assert lge_explorer(plain, ExplorationConfig(untrained_base="disable")) == (None, LGE_UNTRAINED)


@pytest.mark.parametrize("action", ["disable", "refuse", "allow"])
def test_a_trained_base_explores_whatever_the_setting(taught, action):
    explorer = ExplorationConfig(untrained_base=action)
    assert lge_explorer(taught, explorer) == (explorer, LGE_ON)


def test_no_explorer_is_no_lge_for_either_base(plain, taught):
    for policy in (plain, taught):
        assert lge_explorer(policy, None) == (None, LGE_NONE)
        assert lge_explorer(policy, ExplorationConfig(kind="none")) == (None, LGE_NONE)
