"""What every config dataclass shares: field docs, dict -> config, validators.

One source per config: a dataclass field's comment is its documentation, and the CLI
(``agentic_vla.cli._options``) turns the same comment into the option's help; ``from_dict`` is the
one way a mapping (YAML, JSON, a benchmark arm) becomes a config, nested configs included; the
validators below give every "must be a positive integer" the same wording, and say what to change.

Field docs are comments, LeRobot-style, rather than ``field(metadata=...)``, so that the class
still reads as a plain dataclass: the comment block right above a field and the comment on its
own line(s) make its doc. Choices a string field accepts live in ``field(metadata=choices(...))``,
read both by the dataclass's own check (``check_choices``) and by the CLI.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import functools
import inspect
import io
import textwrap
import tokenize
import typing
from typing import Any, Iterable, Sequence

from agentic_vla.errors import ConfigError

CHOICES = "choices"  # field metadata key: the values a field accepts


def choices(values: Iterable[str]) -> dict:
    """``field(default=..., metadata=choices(RETRIEVALS))``: the one list of a field's values."""
    return {CHOICES: tuple(values)}


# ---------------------------------------------------------------------- field docs
@functools.lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """{field name: its doc}: the comment lines right above the field plus the comment(s) on the
    field's own lines, joined into one paragraph ("" for an undocumented field)."""
    docs = {f.name: "" for f in dataclasses.fields(cls)}
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):  # no source (e.g. a frozen build): no docs rather than a crash
        return docs
    comments: dict[int, str] = {}
    code_lines: set[int] = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.COMMENT:
            comments[token.start[0]] = token.string.lstrip("#").strip()
        elif token.type not in (tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT,
                                tokenize.ENDMARKER):
            code_lines.add(token.start[0])
    body = ast.parse(source).body[0].body
    for node in body:
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)) or node.target.id not in docs:
            continue
        above, line = [], node.lineno - 1
        while line in comments and line not in code_lines:  # the contiguous comment block above
            above.insert(0, comments[line])
            line -= 1
        own = [comments[n] for n in range(node.lineno, (node.end_lineno or node.lineno) + 1) if n in comments]
        docs[node.target.id] = " ".join(part for part in (*above, *own) if part)
    return docs


def field_doc(cls: type, path: str) -> str:
    """The doc of the field at a dotted ``path`` (``"grpo.batch_size"``), following nested configs."""
    owner, name = resolve_path(cls, path)
    return field_docs(owner)[name]


def resolve_path(cls: type, path: str) -> tuple[type, str]:
    """(the dataclass that holds the last part of ``path``, that part)."""
    *parents, name = path.split(".")
    owner = cls
    for part in parents:
        kind = nested_config(type_hints(owner)[part])
        if kind is None:
            raise KeyError(f"{owner.__name__}.{part} is not a nested config")
        owner = kind
    if name not in {f.name for f in dataclasses.fields(owner)}:
        raise KeyError(f"{owner.__name__} has no field {name!r}")
    return owner, name


def config_field(cls: type, path: str) -> dataclasses.Field:
    owner, name = resolve_path(cls, path)
    return next(f for f in dataclasses.fields(owner) if f.name == name)


# ---------------------------------------------------------------------- dict -> config
@functools.lru_cache(maxsize=None)
def type_hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def nested_config(hint: Any) -> type | None:
    """The dataclass a field holds (``GRPOConfig``, or ``ExplorationConfig`` of ``... | None``), else None."""
    candidates = typing.get_args(hint) or (hint,)
    kinds = [c for c in candidates if isinstance(c, type) and dataclasses.is_dataclass(c)]
    return kinds[0] if kinds else None


def nested_configs(cls: type) -> dict[str, type]:
    """{field name: config class} for the fields of ``cls`` that hold another config."""
    hints = type_hints(cls)
    return {f.name: kind for f in dataclasses.fields(cls) if (kind := nested_config(hints[f.name])) is not None}


def check_keys(data: dict, valid: Sequence[str], where: str = "", noun: str = "key", hint: str = "") -> None:
    """A ConfigError naming the first key of ``data`` not in ``valid``, and the valid ones."""
    unknown = [key for key in data if key not in valid]
    if unknown:
        prefix = f"{where}: " if where else ""
        raise ConfigError(f"{prefix}unknown {noun} {unknown[0]!r}; valid keys: {', '.join(valid)}{hint}")


def check_nested_keys(cls: type, data: dict, where: str, valid: Sequence[str] | None = None) -> None:
    """``check_keys`` on ``data`` and on every mapping it gives a nested config, all the way down,
    without building anything (a curriculum checks its ``defaults`` before they are complete)."""
    check_keys(data, [f.name for f in dataclasses.fields(cls)] if valid is None else valid, where)
    for name, kind in nested_configs(cls).items():
        if isinstance(data.get(name), dict):
            check_nested_keys(kind, data[name], f"{where}.{name}")


def from_dict(cls: type, data: Any, where: str | None = None):
    """``cls`` built from a mapping of its fields: unknown keys are refused with the valid ones,
    mappings given to nested configs become those configs (recursively), and ``cls`` then checks
    its values itself. An instance of ``cls`` is returned as it is."""
    where = where or cls.__name__
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a mapping of {cls.__name__} fields, got {data!r}")
    check_keys(data, [f.name for f in dataclasses.fields(cls)], where)
    missing = [f.name for f in dataclasses.fields(cls) if f.init and f.name not in data
               and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ConfigError(f"{where} needs {' and '.join(missing)}")
    return cls(**coerce_nested(cls, data, where))


def typed_from_dict(cls: type, data: Any):
    """``from_dict`` for a config whose mapping names its kind in ``"type"`` (policy configs, the
    key ``load_policy`` dispatches on): a mapping of another type is refused."""
    data = dict(data)
    kind = data.pop("type", cls.type)
    if kind != cls.type:
        raise ConfigError(f"This config describes a {kind!r} policy, not {cls.type!r}")
    return from_dict(cls, data)


def coerce_nested(cls: type, data: dict, where: str | None = None) -> dict:
    """``data`` with each mapping given to a nested config turned into that config (``from_dict``)."""
    where = where or cls.__name__
    nested = nested_configs(cls)
    return {key: from_dict(nested[key], value, f"{where}.{key}") if key in nested and isinstance(value, dict)
            else value for key, value in data.items()}


def coerce_fields(config: Any) -> None:
    """In ``__post_init__``: replace the mappings held by nested-config fields with the configs
    (``AdaptRunConfig(grpo={"batch_size": 8})``, a config read back from JSON)."""
    for name, value in coerce_nested(type(config), {k: getattr(config, k) for k in nested_configs(type(config))}).items():
        object.__setattr__(config, name, value)  # object.__setattr__: frozen configs too


def merge_overrides(defaults: dict, overrides: dict) -> dict:
    """``overrides`` over ``defaults``; a mapping over a mapping (a nested config's fields, e.g.
    ``grpo: {...}``) merges key by key, anything else replaces."""
    merged = copy.deepcopy(defaults)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **copy.deepcopy(value)}
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def nest(flat: dict[str, Any]) -> dict:
    """{"grpo.batch_size": 8, "iterations": 2} -> {"grpo": {"batch_size": 8}, "iterations": 2}."""
    out: dict = {}
    for path, value in flat.items():
        *parents, name = path.split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
        node[name] = value
    return out


# ---------------------------------------------------------------------- validators
# Each says what was wrong, what was given and what to change; ``where`` names the field as the
# user wrote it ("AdaptRunConfig.iterations", "Profile quick: iterations").
def is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def positive_int(value: Any, where: str, unit: str = "") -> int:
    if not is_int(value) or value < 1:
        what = f" ({unit})" if unit else ""
        raise ConfigError(f"{where} must be a positive integer{what}, got {value!r}: set it to 1 or more")
    return value


def non_negative_int(value: Any, where: str, zero: str = "") -> int:
    if not is_int(value) or value < 0:
        meaning = f"; 0 {zero}" if zero else ""
        raise ConfigError(f"{where} must be an integer >= 0{meaning}, got {value!r}")
    return value


def positive_ints(config: Any, *names: str, where: str | None = None) -> None:
    """``positive_int`` on each named field of ``config``, named ``<Class>.<field>`` (or ``where``: ``name``)."""
    for name in names:
        positive_int(getattr(config, name), f"{where}: {name}" if where else f"{type(config).__name__}.{name}")


def one_of(value: Any, allowed: Sequence[Any], where: str) -> Any:
    if value not in allowed:
        raise ConfigError(f"{where} must be one of {', '.join(map(str, allowed))}, got {value!r}")
    return value


def check_choices(config: Any) -> None:
    """``one_of`` on every field of ``config`` declared with ``metadata=choices(...)``."""
    for f in dataclasses.fields(config):
        if CHOICES in f.metadata:
            one_of(getattr(config, f.name), f.metadata[CHOICES], f"{type(config).__name__}.{f.name}")
