"""The ``curriculum`` flow as a Prefect deployment on a cron schedule (``agentic-vla serve``).

``build_deployment`` describes one deployment of ``flows.curriculum.curriculum_flow`` per
curriculum file; ``serve_curricula`` registers them with the Prefect server and runs them in this
process (Prefect's ``serve``: it polls the server for due runs and executes each in a subprocess)
until it is interrupted. Scheduled runs execute where ``serve`` runs, so the machine serving is
the learner; with ``rollout_backend: dask`` their rollouts go to the cluster (docs/multi-machine.md).

The deployment passes the curriculum *file* (absolute path), not its contents: the file is read
and validated at the start of every run, so an edit applies from the next scheduled run, and a
file that no longer validates fails that run with the ConfigError that says what to change.
Each run writes under ``<run_dir>/<scheduled start>`` (``dated_subdir``), so nightly runs do not
overwrite each other while the memory they share keeps growing.

The local server is the one ``ops.prefect_server.ensure_server`` starts (127.0.0.1) unless
``PREFECT_API_URL`` names another.
"""

from __future__ import annotations

import re
from pathlib import Path

from agentic_vla.errors import ConfigError

DEFAULT_CRON = "0 3 * * *"  # 03:00 every night (the server's time zone is UTC unless told otherwise)


def deployment_name(curriculum_file: str | Path) -> str:
    """``ops/curricula/libero_object_quick.yaml`` -> ``libero_object_quick``."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", Path(curriculum_file).stem).strip("-") or "curriculum"


def check_cron(cron: str) -> str:
    from prefect.client.schemas.schedules import CronSchedule

    try:
        CronSchedule(cron=cron)  # Prefect's own parser, the one the server schedules with
    except ValueError:
        raise ConfigError(f"--cron {cron!r} is not a cron expression: five fields, minute hour day month weekday, "
                          "e.g. '0 3 * * *' for 03:00 every day") from None
    return cron


def build_deployment(curriculum_file: str | Path, cron: str | None = DEFAULT_CRON, name: str | None = None,
                     run_dir: str | None = None, dated_subdir: bool = True, tags: list[str] | None = None):
    """A ``RunnerDeployment`` of the curriculum flow for ``curriculum_file`` on ``cron``.

    The file is validated now (a typo should fail here, not at 03:00). ``cron=None`` deploys without
    a schedule (runs start only when triggered). ``run_dir`` replaces the file's."""
    from prefect.deployments.runner import EntrypointType

    from flows.curriculum import curriculum_flow
    from flows.curriculum_config import CurriculumConfig

    path = Path(curriculum_file).resolve()
    config = CurriculumConfig.from_yaml(path, run_dir=run_dir)
    if cron is not None:
        check_cron(cron)
    parameters = {"config": str(path), "run_dir": run_dir, "dated_subdir": dated_subdir}
    description = (f"Curriculum {path.name}: adapt {config.plan()[0].task} and {len(config.plan()) - 1} more "
                   f"task(s) in order, memory {config.memory}, runs under {config.run_dir}")
    # A module entrypoint: the flow is imported from the installed package wherever the runner's
    # working directory is.
    return curriculum_flow.to_deployment(name or deployment_name(path), cron=cron, parameters=parameters,
                                         description=description, tags=["curriculum", *(tags or [])],
                                         entrypoint_type=EntrypointType.MODULE_PATH)


def deployment_full_name(deployment) -> str:
    """``<flow name>/<deployment name>``, what ``run_deployment`` and ``prefect deployment run`` take."""
    return f"curriculum/{deployment.name}"


def trigger(deployment) -> str:
    """Register ``deployment`` and schedule one run of it now; returns the flow run id.
    ``serve`` picks the run up as soon as it starts polling."""
    from prefect.deployments import run_deployment

    deployment.apply()
    flow_run = run_deployment(deployment_full_name(deployment), timeout=0)
    return str(flow_run.id)


def serve_curricula(deployments: list, run_now: bool = False, limit: int = 1) -> None:
    """Register ``deployments`` and execute their runs here until interrupted (Ctrl-C, SIGTERM).

    ``limit=1``: one curriculum at a time, since every run wants all the cores. ``run_now``
    schedules one run of each immediately, besides the cron schedule. On shutdown Prefect pauses
    the deployments, so no runs pile up while nothing serves them; serving again un-pauses them."""
    from prefect import serve

    import os

    if not deployments:
        raise ConfigError("nothing to serve: pass at least one curriculum file")
    # Each run is a subprocess of this one: torch.set_num_threads here would not reach it, the
    # environment does (one thread per process, PLATFORM.md; set OMP_NUM_THREADS to change it).
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if run_now:
        for deployment in deployments:
            print(f"scheduled a run of {deployment_full_name(deployment)} now: flow run {trigger(deployment)}")
    serve(*deployments, limit=limit, print_starting_message=True)
