"""CLI options generated from a config dataclass: one source for names, types, defaults and help.

A command lists its config's fields with ``config_options``: every plain field (str, int, float,
bool, or one of these or None) becomes ``--field-name`` in the dataclass's field order, and a
field holding a nested config contributes the ``Option`` entries the command names for it (say
``grpo.batch_size``) at that field's place. Each option's type, default, choices and help come
from the field: the help is the field's doc (``agentic_vla.config.field_docs``) plus its default.
Options the user does not give are absent from the parsed namespace (``argparse.SUPPRESS``), so
the dataclass's own default applies: the CLI holds no default of its own.

The configs import torch; a command's options are therefore only built when that command is
being parsed or asked for its help (``add_command``), so that ``agentic-vla --help`` stays fast.
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from agentic_vla.config import CHOICES, config_field, field_doc, resolve_path, type_hints

UNSET = object()  # Option.const of an option that takes a value


@dataclass(frozen=True)
class Option:
    """One command-line option and the config field it sets."""

    path: str  # dotted field path inside the command's config: "iterations", "grpo.batch_size"
    flag: str | None = None  # default: --<last part of path, dashes for underscores> (--no-<...> for a True bool)
    doc: str | None = None  # the field whose doc is the help, when not ``path`` itself
    choices: Sequence[Any] | None = None  # default: the field's metadata choices
    const: Any = UNSET  # a switch that sets ``path`` to this value (e.g. explorer=None)
    type: Callable[[str], Any] | None = None  # parses one value; default: the field's type
    repeat: bool = False  # may be given several times; the values arrive as a list
    nargs: str | None = None  # "+": one or more values after the flag, as a list
    metavar: str | None = None
    also: tuple[str, ...] = ()  # further field paths that get the same value

    @property
    def dest(self) -> str:
        return self.option_string.lstrip("-").replace("-", "_")

    @property
    def option_string(self) -> str:
        return self.flag or "--" + self.path.rsplit(".", 1)[-1].replace("_", "-")


def _base_type(hint: Any) -> Any:
    """``int`` for ``int | None``; any other hint as it is."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return hint


def _hint(cls: type, path: str) -> Any:
    owner, name = resolve_path(cls, path)
    return _base_type(type_hints(owner)[name])


def is_plain(cls: type, name: str) -> bool:
    """A field the CLI sets directly: str, int, float or bool (or one of them or None)."""
    return _hint(cls, name) in (str, int, float, bool)


def config_options(cls: type, nested: dict[str, Sequence[Option]] | None = None,
                   rename: dict[str, Option] | None = None, skip: Sequence[str] = ()) -> list[Option]:
    """The options of a command on ``cls``, in field order: each plain field as ``--name`` (or
    as ``rename[name]``), and for a nested-config field the options ``nested[name]`` lists."""
    nested, rename = nested or {}, rename or {}
    out: list[Option] = []
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        if f.name in nested:
            out.extend(nested[f.name])
        elif is_plain(cls, f.name):
            out.append(rename.get(f.name) or bool_option(cls, f.name))
    return out


def bool_option(cls: type, name: str) -> Option:
    """``--name`` for a plain field; a bool that defaults to True is switched off by ``--no-name``."""
    f = config_field(cls, name)
    if _hint(cls, name) is bool and f.default is True:
        return Option(name, "--no-" + name.replace("_", "-"))
    return Option(name)


def default_of(cls: type, path: str) -> Any:
    f = config_field(cls, path)
    return f.default  # MISSING for a required field or one with a default_factory


def help_text(cls: type, option: Option) -> str:
    """The field's doc, plus its default where the doc cannot already say it (a plain default
    that is not None, "" or a bool)."""
    doc = field_doc(cls, option.doc or option.path)
    default = default_of(cls, option.path)
    shown = option.const is UNSET and not isinstance(default, bool) \
        and default not in (None, "", dataclasses.MISSING) and _hint(cls, option.path) is not bool
    return f"{doc} (default: {default})" if shown else doc


def add_options(parser: argparse.ArgumentParser, cls: type, options: Sequence[Option]) -> None:
    for option in options:
        f = config_field(cls, option.path)
        kwargs: dict[str, Any] = {"dest": option.dest, "default": argparse.SUPPRESS,
                                  # argparse formats help with %: a doc's "50%" must stay literal
                                  "help": help_text(cls, option).replace("%", "%%")}
        hint = _hint(cls, option.path)
        if option.const is not UNSET:
            kwargs.update(action="store_const", const=option.const)
        elif hint is bool:
            kwargs.update(action="store_const", const=not f.default)
        else:
            choices = option.choices if option.choices is not None else f.metadata.get(CHOICES)
            kwargs.update(type=option.type or hint, choices=list(choices) if choices else None,
                          metavar=option.metavar)
            if option.repeat:
                kwargs.update(action="append")
            if option.nargs:
                kwargs.update(nargs=option.nargs)
            required = f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
            if required and "." not in option.path:
                kwargs.update(required=True)
        parser.add_argument(option.option_string, **kwargs)


def given(args: argparse.Namespace, options: Sequence[Option]) -> dict[str, Any]:
    """{field path: value} for the options the command line gave."""
    out: dict[str, Any] = {}
    for option in options:
        if hasattr(args, option.dest):
            for path in (option.path, *option.also):
                out[path] = getattr(args, option.dest)
    return out


class _LazyParser(argparse.ArgumentParser):
    """A subcommand's parser that adds its options the first time it parses or prints help:
    argparse only asks the subcommand actually given, so the others never import their config."""

    build: Callable[[argparse.ArgumentParser], None] | None = None

    def _ensure_built(self) -> None:
        build, self.build = self.build, None
        if build is not None:
            build(self)

    def parse_known_args(self, args=None, namespace=None):
        self._ensure_built()
        return super().parse_known_args(args, namespace)

    def format_help(self) -> str:
        self._ensure_built()
        return super().format_help()

    def format_usage(self) -> str:
        self._ensure_built()
        return super().format_usage()


def add_command(subparsers, name: str, build: Callable[[argparse.ArgumentParser], None], **parser_kwargs):
    """Add subcommand ``name``, whose options ``build`` adds when it is the command being parsed."""
    saved = subparsers._parser_class  # argparse has no per-parser class argument; restored at once
    subparsers._parser_class = _LazyParser
    try:
        parser = subparsers.add_parser(name, **parser_kwargs)
    finally:
        subparsers._parser_class = saved
    parser.build = build
    return parser


__all__ = ["Option", "add_command", "add_options", "config_options", "given", "help_text"]
