"""agentic_vla.config: field docs, the one dict -> config path, the shared validators."""

from dataclasses import dataclass, field
from types import SimpleNamespace

import pytest

from agentic_vla.config import (check_choices, choices, field_doc, field_docs, from_dict, merge_overrides, nest,
                                non_negative_int, positive_int, positive_ints)
from agentic_vla.errors import ConfigError


@dataclass
class Inner:
    size: int = 2  # how many
    name: str = "a"

    def __post_init__(self) -> None:
        positive_ints(self, "size")


@dataclass
class Outer:
    task: str  # the task
    # a doc in two lines
    # above its field
    inner: Inner = field(default_factory=Inner)
    maybe: Inner | None = None  # an optional nested config
    # a comment separated by a blank line belongs to no field

    mode: str = field(default="x", metadata=choices(("x", "y")))  # which mode


def test_field_docs_are_the_comments_above_and_beside_each_field():
    assert field_docs(Outer) == {"task": "the task", "inner": "a doc in two lines above its field",
                                 "maybe": "an optional nested config", "mode": "which mode"}
    assert field_docs(Inner)["name"] == ""  # undocumented: empty, so a test can insist on one
    assert field_doc(Outer, "inner.size") == "how many"


def test_from_dict_builds_nested_configs_and_names_bad_keys():
    built = from_dict(Outer, {"task": "t", "inner": {"size": 3}, "maybe": {"name": "b"}})
    assert built == Outer("t", Inner(3), Inner(2, "b"))
    assert from_dict(Outer, built) is built
    with pytest.raises(ConfigError, match=r"^Outer.inner: unknown key 'sise'; valid keys: size, name$"):
        from_dict(Outer, {"task": "t", "inner": {"sise": 3}})
    with pytest.raises(ConfigError, match=r"^Outer needs task$"):
        from_dict(Outer, {})
    with pytest.raises(ConfigError, match="must be a mapping of Outer fields"):
        from_dict(Outer, ["t"])
    # the nested config's own check runs, with its own name
    with pytest.raises(ConfigError, match="Inner.size must be a positive integer, got 0: set it to 1 or more"):
        from_dict(Outer, {"task": "t", "inner": {"size": 0}})


def test_merge_and_nest():
    assert merge_overrides({"a": 1, "inner": {"size": 2, "name": "a"}}, {"inner": {"size": 5}, "b": 2}) == \
        {"a": 1, "inner": {"size": 5, "name": "a"}, "b": 2}
    assert merge_overrides({"inner": {"size": 2}}, {"inner": None}) == {"inner": None}  # not a mapping: replaces
    assert nest({"inner.size": 3, "task": "t"}) == {"inner": {"size": 3}, "task": "t"}


@pytest.mark.parametrize("value", [0, -1, 1.0, True, "2", None])
def test_positive_int_refuses_what_is_not_a_count(value):
    with pytest.raises(ConfigError, match=r"^X.n must be a positive integer, got .*: set it to 1 or more$"):
        positive_int(value, "X.n")


def test_other_validators_say_what_the_value_means():
    assert positive_int(3, "X.n") == 3 and non_negative_int(0, "X.workers") == 0
    with pytest.raises(ConfigError, match=r"X.workers must be an integer >= 0; 0 runs in-process, got -1"):
        non_negative_int(-1, "X.workers", zero="runs in-process")
    with pytest.raises(ConfigError, match=r"Outer.mode must be one of x, y, got 'z'"):
        check_choices(Outer("t", mode="z"))
    with pytest.raises(ConfigError, match=r"^Profile quick: iterations must be a positive integer"):
        positive_ints(SimpleNamespace(iterations=0), "iterations", where="Profile quick")
