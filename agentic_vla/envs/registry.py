"""The task registry: every task a user can name, and ``make_env`` to build one.

Names: ``robosuite/<task>`` (lift, stack, pick_place_{milk,bread,cereal,can},
nut_assembly_{square,round}, door) and ``<libero suite>/<index>`` for the 40 LIBERO tasks; a LIBERO
task's own long name (e.g. ``pick_up_the_alphabet_soup_and_place_it_in_the_basket``) works too.
"""

from __future__ import annotations

import difflib
from functools import lru_cache

from agentic_vla.envs.base import EnvConfig, ManipulationEnv, TaskSpec, validate_instruction
from agentic_vla.errors import UnknownTaskError


@lru_cache(maxsize=1)
def _registry() -> dict[str, TaskSpec]:
    from agentic_vla.envs.libero_tasks import libero_task_specs
    from agentic_vla.envs.robosuite_tasks import robosuite_task_specs

    specs = robosuite_task_specs() + libero_task_specs()
    for spec in specs:  # a registered instruction that would not validate is a bug here, not user input
        validate_instruction(spec.instruction)
    return {spec.name: spec for spec in specs}


def list_tasks(suite: str | None = None) -> list[TaskSpec]:
    specs = list(_registry().values())
    if suite is None:
        return specs
    suites = sorted({s.suite for s in specs})
    if suite not in suites:
        raise UnknownTaskError(f"unknown suite {suite!r}; suites are: {', '.join(suites)}")
    return [s for s in specs if s.suite == suite]


def get_task(name: str) -> TaskSpec:
    registry = _registry()
    if name in registry:
        return registry[name]
    by_long_name = {s.metadata.get("libero_name"): s for s in registry.values() if s.metadata.get("libero_name")}
    if name in by_long_name:
        return by_long_name[name]
    close = difflib.get_close_matches(name, list(registry) + list(by_long_name), n=3, cutoff=0.5)
    hint = f" Did you mean: {', '.join(close)}?" if close else ""
    raise UnknownTaskError(
        f"unknown task {name!r}.{hint} Registered tasks: {', '.join(registry)} "
        "(run `agentic-vla tasks` for their instructions)."
    )


def make_env(task: str | TaskSpec, config: EnvConfig | None = None) -> ManipulationEnv:
    spec = task if isinstance(task, TaskSpec) else get_task(task)
    return spec.factory(spec, config or EnvConfig())
