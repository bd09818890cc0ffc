"""``CurriculumConfig``: a list of tasks the ``curriculum`` flow adapts to one after another.

Written as YAML (``ops/curricula/*.yaml``, schema in ``docs/curriculum.md``)::

    base_checkpoint: runs/sft/checkpoints/seed0
    memory: runs/memory              # one store for every task: it grows as the curriculum goes
    run_dir: runs/curriculum-object  # task i adapts in run_dir/NN-<task>
    base_from: base                  # or "previous": start each task from the last one's policy
    repeat: 1                        # passes over the list
    defaults:                        # AdaptRunConfig fields applied to every task
      iterations: 2
      grpo: {group_size: 4, batch_size: 8}
    tasks:
      - libero_object/0              # a task name alone ...
      - task: libero_object/1        # ... or a task with its own AdaptRunConfig fields
        iterations: 4

Everything is checked when the file is read, before any task runs: unknown keys (with the list of
valid ones), unknown task names, and every task's complete ``AdaptRunConfig``.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agentic_vla.envs import get_task
from agentic_vla.errors import ConfigError
from flows.adapt_config import AdaptRunConfig
from flows.config import default_run_dir

BASE_FROM = ("base", "previous")
# Curriculum-level settings: the same for every task, so a task may not override them.
_CURRICULUM_LEVEL = ("task", "base_checkpoint", "memory", "run_dir")


def _adapt_fields() -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(AdaptRunConfig)}


def _nested_dataclasses() -> dict[str, type]:
    """AdaptRunConfig fields whose value is itself a config dataclass (grpo, reward, explorer, ...):
    their YAML mappings are merged key by key and their keys checked too."""
    hints = typing.get_type_hints(AdaptRunConfig)
    nested = {}
    for name in _adapt_fields():
        candidates = typing.get_args(hints[name]) or (hints[name],)
        kinds = [c for c in candidates if dataclasses.is_dataclass(c)]
        if kinds:
            nested[name] = kinds[0]
    return nested


def check_adapt_overrides(values: Any, where: str) -> dict:
    """``values`` as a dict of AdaptRunConfig fields, or a ConfigError naming the bad key and the valid ones."""
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"{where} must be a mapping of AdaptRunConfig fields, got {values!r}")
    valid = [name for name in _adapt_fields() if name not in _CURRICULUM_LEVEL]
    for key, value in values.items():
        if key in _CURRICULUM_LEVEL and key != "task":
            raise ConfigError(f"{where}.{key}: {key} is set once for the whole curriculum, at the top level of the file")
        if key not in valid:
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys: {', '.join(valid)}")
        kind = _nested_dataclasses().get(key)
        if kind is not None and isinstance(value, dict):
            fields = [f.name for f in dataclasses.fields(kind)]
            unknown = [k for k in value if k not in fields]
            if unknown:
                raise ConfigError(f"{where}.{key}: unknown key {unknown[0]!r}; valid keys: {', '.join(fields)}")
    return dict(values)


def merge_overrides(defaults: dict, overrides: dict) -> dict:
    """``overrides`` over ``defaults``; mappings of nested configs (grpo: {...}) merge key by key."""
    merged = copy.deepcopy(defaults)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = {**merged[key], **copy.deepcopy(value)}
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def task_slug(task: str) -> str:
    """A folder-name form of a task name: ``libero_object/0`` -> ``libero_object-0``."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "-", task).strip("-")


@dataclass
class CurriculumItem:
    """One task of the curriculum and its own AdaptRunConfig fields (over the curriculum's defaults)."""

    task: str
    overrides: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.task, str) or not self.task:
            raise ConfigError(f"CurriculumItem.task must be a task name (see `agentic-vla tasks`), got {self.task!r}")
        self.task = get_task(self.task).name  # raises UnknownTaskError listing what exists
        self.overrides = check_adapt_overrides(self.overrides, f"tasks[{self.task}]")

    @classmethod
    def parse(cls, value: Any, position: int) -> "CurriculumItem":
        """A YAML list entry: a task name, or a mapping with ``task`` and AdaptRunConfig fields."""
        if isinstance(value, CurriculumItem):
            return value
        if isinstance(value, str):
            return cls(value)
        if isinstance(value, dict):
            if "task" not in value:
                raise ConfigError(f"tasks[{position}] has no 'task' key: write `- task: libero_object/0` "
                                  "(plus AdaptRunConfig fields for this task) or just `- libero_object/0`")
            rest = {k: v for k, v in value.items() if k != "task"}
            if set(rest) == {"overrides"} and isinstance(rest["overrides"], dict):
                rest = rest["overrides"]  # the dataclass's own spelling, as to_dict writes it
            return cls(value["task"], rest)
        raise ConfigError(f"tasks[{position}] must be a task name or a mapping with a 'task' key, got {value!r}")


@dataclass
class CurriculumConfig:
    """Adapt ``base_checkpoint`` to ``tasks`` in order, all reading from and writing to ``memory``."""

    base_checkpoint: str  # a policy folder written by `agentic-vla sft`
    tasks: list[CurriculumItem | str]
    memory: str = "runs/memory"
    run_dir: str = field(default_factory=lambda: default_run_dir("curriculum"))
    defaults: dict = field(default_factory=dict)  # AdaptRunConfig fields applied to every task
    repeat: int = 1  # passes over the task list (a task met again warm-starts from its own entry)
    # "base": every task starts from base_checkpoint (plus the memory's warm start);
    # "previous": each task starts from the policy the task before it ended with.
    base_from: str = "base"

    def __post_init__(self) -> None:
        if not isinstance(self.tasks, list) or not self.tasks:
            raise ConfigError("CurriculumConfig.tasks must be a non-empty list of task names "
                              "(see `agentic-vla tasks`)")
        self.tasks = [CurriculumItem.parse(value, i) for i, value in enumerate(self.tasks)]
        self.defaults = check_adapt_overrides(self.defaults, "defaults")
        if isinstance(self.repeat, bool) or not isinstance(self.repeat, int) or self.repeat < 1:
            raise ConfigError(f"CurriculumConfig.repeat must be a positive integer (passes over the tasks), "
                              f"got {self.repeat!r}")
        if self.base_from not in BASE_FROM:
            raise ConfigError(f"CurriculumConfig.base_from must be one of {', '.join(BASE_FROM)}, got {self.base_from!r}")
        if not isinstance(self.memory, str) or not self.memory:
            raise ConfigError("CurriculumConfig.memory must name the Experience Memory store folder")
        # Every task's full configuration, now: a typo in the last task must not wait an hour to show.
        for index in range(len(self.plan())):
            self.adapt_config(index)

    # ------------------------------------------------------------------ reading
    @classmethod
    def from_dict(cls, data: Any, **overrides: Any) -> "CurriculumConfig":
        if not isinstance(data, dict):
            raise ConfigError(f"a curriculum is a mapping with base_checkpoint and tasks, got {type(data).__name__}")
        data = {**data, **{k: v for k, v in overrides.items() if v is not None}}
        valid = [f.name for f in dataclasses.fields(cls)]
        unknown = [k for k in data if k not in valid]
        if unknown:
            raise ConfigError(f"unknown curriculum key {unknown[0]!r}; valid keys: {', '.join(valid)} "
                              "(AdaptRunConfig fields go under `defaults:` or a task)")
        missing = [k for k in ("base_checkpoint", "tasks") if k not in data]
        if missing:
            raise ConfigError(f"the curriculum needs {' and '.join(missing)}")
        return cls(**data)

    @classmethod
    def from_yaml(cls, path: str | Path, **overrides: Any) -> "CurriculumConfig":
        """Read a curriculum file; ``overrides`` (e.g. ``run_dir``) replace its top-level keys when not None.
        Relative paths in the file stay relative to the working directory, as on the command line."""
        import yaml

        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"no curriculum file at {path}: see ops/curricula/ for examples")
        try:
            data = yaml.safe_load(path.read_text())
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path} is not valid YAML: {' '.join(str(exc).split())}") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path} is not a text file (not UTF-8): pass a curriculum YAML file") from None
        except (OSError, RecursionError) as exc:
            raise ConfigError(f"{path} cannot be read as a curriculum ({type(exc).__name__})") from None
        try:
            return cls.from_dict(data, **overrides)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc

    # ------------------------------------------------------------------ what runs
    def plan(self) -> list[CurriculumItem]:
        """The tasks in the order they run: the list, ``repeat`` times."""
        return [item for _ in range(self.repeat) for item in self.tasks]

    def task_run_dir(self, index: int) -> str:
        """``run_dir/NN-<task>``: the position first, so folders list in curriculum order."""
        return str(Path(self.run_dir) / f"{index:02d}-{task_slug(self.plan()[index].task)}")

    def adapt_config(self, index: int, base_checkpoint: str | None = None) -> AdaptRunConfig:
        """The AdaptRunConfig of the ``index``-th task of the plan. ``base_checkpoint`` replaces the
        curriculum's (``base_from: previous`` passes the previous task's final policy)."""
        item = self.plan()[index]
        values = merge_overrides(self.defaults, item.overrides)
        return AdaptRunConfig(task=item.task, base_checkpoint=base_checkpoint or self.base_checkpoint,
                              memory=self.memory, run_dir=self.task_run_dir(index), **values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
