"""``CurriculumConfig``: a list of tasks the ``curriculum`` flow adapts to one after another.

Written as YAML (``ops/curricula/*.yaml``, schema in ``docs/curriculum.md``)::

    base_checkpoint: runs/sft/checkpoints/seed0
    memory: runs/memory              # one store for every task: it grows as the curriculum goes
    run_dir: runs/curriculum-object  # task i adapts in run_dir/NN-<task slug>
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

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agentic_vla.config import check_keys, check_nested_keys, from_dict, merge_overrides, one_of, positive_int
from agentic_vla.envs import get_task
from agentic_vla.errors import ConfigError
from flows.adapt_config import AdaptRunConfig
from flows.config import default_run_dir

BASE_FROM = ("base", "previous")
# Curriculum-level settings: the same for every task, so a task may not override them.
_CURRICULUM_LEVEL = ("task", "base_checkpoint", "memory", "run_dir")


def check_adapt_overrides(values: Any, where: str) -> dict:
    """``values`` as a dict of AdaptRunConfig fields, or a ConfigError naming the bad key and the valid ones."""
    if values is None:
        return {}
    if not isinstance(values, dict):
        raise ConfigError(f"{where} must be a mapping of AdaptRunConfig fields, got {values!r}")
    for key in values:
        if key in _CURRICULUM_LEVEL and key != "task":
            raise ConfigError(f"{where}.{key}: {key} is set once for the whole curriculum, at the top level of the file")
    valid = [f.name for f in dataclasses.fields(AdaptRunConfig) if f.name not in _CURRICULUM_LEVEL]
    check_nested_keys(AdaptRunConfig, values, where, valid)
    return dict(values)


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
    # root folder of the run (default runs/curriculum-<time>): task i adapts in run_dir/NN-<task
    # slug>; reuse it to resume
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
        positive_int(self.repeat, "CurriculumConfig.repeat", unit="passes over the tasks")
        one_of(self.base_from, BASE_FROM, "CurriculumConfig.base_from")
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
        check_keys(data, [f.name for f in dataclasses.fields(cls)], noun="curriculum key",
                   hint=" (AdaptRunConfig fields go under `defaults:` or a task)")
        return from_dict(cls, data, "the curriculum")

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
        """``run_dir/NN-<task slug>``: the position first, so folders list in curriculum order. A
        folder named by the curriculum's former slug (``00-libero_object-0``) is resumed, not redone."""
        task = self.plan()[index].task
        path = Path(self.run_dir) / f"{index:02d}-{get_task(task).slug}"
        legacy = Path(self.run_dir) / f"{index:02d}-{task.replace('/', '-')}"
        return str(legacy if legacy.is_dir() and not path.exists() else path)

    def adapt_config(self, index: int, base_checkpoint: str | None = None) -> AdaptRunConfig:
        """The AdaptRunConfig of the ``index``-th task of the plan. ``base_checkpoint`` replaces the
        curriculum's (``base_from: previous`` passes the previous task's final policy)."""
        item = self.plan()[index]
        values = merge_overrides(self.defaults, item.overrides)
        return from_dict(AdaptRunConfig, {**values, "task": item.task, "memory": self.memory,
                                          "base_checkpoint": base_checkpoint or self.base_checkpoint,
                                          "run_dir": self.task_run_dir(index)}, f"tasks[{item.task}]")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
