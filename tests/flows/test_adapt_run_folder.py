"""A run folder knows what it belongs to; resume falls back to the newest intact checkpoint; the
CLI refuses bad runs in one line (exit 2) before a flow run or a file exists. No Prefect server is
needed: every refusal here happens before the flow starts (``resume_task.fn`` runs the task's body)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from agentic_vla.cli import main
from agentic_vla.errors import ConfigError
from agentic_vla.rl.update import GRPOConfig
from flows.adapt_config import AdaptRunConfig

TASK = "robosuite/lift"


def config(base: str, run_dir: Path, **overrides) -> AdaptRunConfig:
    settings = dict(task=TASK, base_checkpoint=base, run_dir=str(run_dir), memory=str(run_dir.parent / "memory"),
                    iterations=2, grpo=GRPOConfig(group_size=2, batch_size=4, epochs=1), eval_episodes=1,
                    eval_before=False, workers=0, max_steps=8)
    return AdaptRunConfig(**{**settings, **overrides})


def checkpoints(base: str, run_dir: Path, count: int) -> None:
    """``count`` real checkpoints 0000.. of the base policy, as the loop writes them."""
    from agentic_vla.policy import load_policy
    from flows.adapt import LoopState, save_checkpoint
    from tasks.decompose import decompose_instruction
    from agentic_vla.rl.capability import CapabilityTracker

    policy = load_policy(base)
    for i in range(count):
        tracker = CapabilityTracker(decompose_instruction("lift the cube"))
        save_checkpoint(run_dir, policy, None, LoopState(i, tracker, [{"iteration": j} for j in range(i)], None, {}))


def test_a_folder_of_another_task_is_refused_naming_the_difference_and_left_as_it_was(base_checkpoint, tmp_path):
    from flows.run_folder import prepare_run_dir

    run_dir = tmp_path / "run"
    prepare_run_dir(config(base_checkpoint, run_dir))
    checkpoints(base_checkpoint, run_dir, 1)
    recorded = (run_dir / "adapt_config.json").read_bytes()
    with pytest.raises(ConfigError, match=r"belongs to another run \(task \"robosuite/lift\" there, \"robosuite/door\" now"):
        prepare_run_dir(config(base_checkpoint, run_dir, task="robosuite/door"))
    with pytest.raises(ConfigError, match=r"reward.kind \"ars\" there, \"binary\" now"):
        prepare_run_dir(config(base_checkpoint, run_dir, reward={"kind": "binary"}))
    assert (run_dir / "adapt_config.json").read_bytes() == recorded
    prepare_run_dir(config(base_checkpoint, run_dir, iterations=5, workers=1))  # more iterations, other workers: a resume


def test_fewer_iterations_than_done_is_refused_without_overwriting_the_config(base_checkpoint, tmp_path):
    from flows.run_folder import prepare_run_dir

    run_dir = tmp_path / "run"
    prepare_run_dir(config(base_checkpoint, run_dir, iterations=3))
    checkpoints(base_checkpoint, run_dir, 3)  # 0000, 0001, 0002: two iterations done
    recorded = (run_dir / "adapt_config.json").read_bytes()
    with pytest.raises(ConfigError, match="already holds 2 iterations"):
        prepare_run_dir(config(base_checkpoint, run_dir, iterations=1))
    assert (run_dir / "adapt_config.json").read_bytes() == recorded


def test_checkpoints_without_a_recorded_config_are_refused(base_checkpoint, tmp_path):
    from flows.run_folder import check_run_dir

    run_dir = tmp_path / "run"
    checkpoints(base_checkpoint, run_dir, 1)
    with pytest.raises(ConfigError, match="no adapt_config.json"):
        check_run_dir(config(base_checkpoint, run_dir))


@pytest.mark.parametrize("damage", ["truncated state", "empty state", "wrong iteration", "damaged weights"])
def test_resume_falls_back_to_the_newest_intact_checkpoint_with_a_warning(base_checkpoint, tmp_path, caplog, damage):
    from flows.adapt import resume_task

    run_dir = tmp_path / "run"
    checkpoints(base_checkpoint, run_dir, 3)
    newest = run_dir / "iterations" / "0002"
    state = newest / "state.json"
    if damage == "truncated state":
        state.write_text(state.read_text()[:40])
    elif damage == "empty state":
        state.write_text("")
    elif damage == "wrong iteration":
        state.write_text(json.dumps({**json.loads(state.read_text()), "iteration": 7}))
    else:
        weights = next((newest / "policy").glob("*.safetensors"))
        weights.write_bytes(weights.read_bytes()[:100])
    with caplog.at_level(logging.WARNING, logger="flows.adapt"):
        policy, loop = resume_task.fn(run_dir)
    assert loop.iteration == 1 and policy is not None
    assert "iterations/0002 cannot be read" in caplog.text and "using the one before it" in caplog.text


def test_state_json_is_written_durably_through_a_temporary_file(base_checkpoint, tmp_path):
    run_dir = tmp_path / "run"
    checkpoints(base_checkpoint, run_dir, 1)
    folder = run_dir / "iterations" / "0000"
    assert json.loads((folder / "state.json").read_text())["iteration"] == 0
    assert not list(folder.glob("*.tmp")) and not list((run_dir / "iterations").glob("*.partial"))


# ----------------------------------------------------------------------------- the CLI, one line each

def adapt_cli(capsys, base: str, run_dir: Path, *extra: str) -> tuple[int, str]:
    code = main(["adapt", "--task", TASK, "--base", base, "--iterations", "2", "--group-size", "2", "--batch-size", "4",
                 "--max-steps", "8", "--workers", "0", "--eval-episodes", "1", "--no-em", "--run-dir", str(run_dir), *extra])
    return code, capsys.readouterr().err


def test_cli_refuses_a_folder_of_another_task_in_one_line(base_checkpoint, tmp_path, capsys):
    from flows.run_folder import prepare_run_dir

    run_dir = tmp_path / "run"
    prepare_run_dir(config(base_checkpoint, run_dir, task="robosuite/door", use_memory=False))
    code, err = adapt_cli(capsys, base_checkpoint, run_dir)
    assert code == 2 and err.count("\n") == 1 and err.startswith("error: ") and "task" in err and "Traceback" not in err


def test_cli_refuses_a_base_edited_to_another_architecture_before_making_the_run_folder(base_checkpoint, tmp_path, capsys):
    import shutil

    base = tmp_path / "edited-base"
    shutil.copytree(base_checkpoint, base)
    settings = json.loads((base / "config.json").read_text())
    settings["d_model"] = settings.get("d_model", 128) * 2
    (base / "config.json").write_text(json.dumps(settings))
    code, err = adapt_cli(capsys, str(base), tmp_path / "run")
    assert code == 2 and err.count("\n") == 1 and "cannot be loaded" in err
    assert not (tmp_path / "run").exists()


def test_cli_refuses_a_missing_key_variable_without_naming_what_was_typed(base_checkpoint, tmp_path, capsys, monkeypatch):
    typed = "PLAIN_LOOKING_NAME_THAT_IS_UNSET"
    monkeypatch.delenv(typed, raising=False)
    code, err = adapt_cli(capsys, base_checkpoint, tmp_path / "run", "--decomposer", "llm", "--llm-model", "m",
                          "--api-key-env", typed)
    assert code == 2 and err.count("\n") == 1 and typed not in err and not (tmp_path / "run").exists()
    code, err = adapt_cli(capsys, base_checkpoint, tmp_path / "run", "--decomposer", "llm", "--llm-model", "m",
                          "--api-key-env", "hf_AbCdEfGhIjKlMnOpQrStUvWxYz012345")
    assert code == 2 and err.count("\n") == 1 and "hf_AbCd" not in err and not (tmp_path / "run").exists()


def test_cli_binary_curriculum_file_is_one_line(tmp_path, capsys):
    path = tmp_path / "curriculum.yaml"
    path.write_bytes(bytes(range(256)) * 4)
    assert main(["curriculum", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a text file" in err


def test_cli_unexpected_errors_are_one_line_too(tmp_path, capsys, monkeypatch):
    from agentic_vla.cli import error_line

    line = error_line(RuntimeError("first line\nsecond line\n\tthird"))
    assert line.count("\n") == 0 and line.startswith("error: RuntimeError: first line second line third")
    assert "AGENTIC_VLA_DEBUG=1" in line


@pytest.mark.parametrize("options", [{"url": "http://127.0.0.1:1/p", "api_key_env": "ghp_0123456789abcdefABCDEF0123456789abcd"},
                                     {"url": "http://user:hunter2-pass@127.0.0.1:1/p"}])
def test_a_config_with_a_key_in_its_critic_options_is_refused_before_it_is_recorded(base_checkpoint, tmp_path, options):
    from agentic_vla.critics import CriticConfig

    with pytest.raises(ConfigError) as error:
        config(base_checkpoint, tmp_path / "run", critic=CriticConfig("http", options))
    assert "ghp_0123" not in str(error.value) and "hunter2" not in str(error.value)
    assert not (tmp_path / "run").exists()


def test_prefect_console_prints_a_failed_runs_exception_on_one_line(monkeypatch):
    import io

    from prefect.logging.handlers import PrefectConsoleHandler

    from agentic_vla.cli._common import one_line_tracebacks

    monkeypatch.delenv("AGENTIC_VLA_DEBUG", raising=False)
    stream = io.StringIO()
    handler = PrefectConsoleHandler(stream=stream)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    logger = logging.getLogger("prefect.test-one-line")
    logger.addHandler(handler)
    try:
        one_line_tracebacks()
        try:
            raise ConfigError("the run folder belongs to\nanother run")
        except ConfigError:
            logger.exception("Encountered exception during execution:")
    finally:
        logger.removeHandler(handler)
    text = stream.getvalue().strip()
    assert "\n" not in text and "Traceback" not in text
    assert "Encountered exception during execution:" in text and "ConfigError: the run folder belongs to another run" in text
