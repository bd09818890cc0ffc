"""Commands generated from their config dataclass: --help and the field docs cannot disagree."""

import dataclasses
import json
import re
import subprocess
import sys

import pytest

from agentic_vla.cli import build_parser, main

TASK = "robosuite/lift"


@pytest.fixture
def base(tmp_path):
    (tmp_path / "base").mkdir()
    (tmp_path / "base" / "config.json").write_text("{}")  # all AdaptRunConfig checks of a checkpoint
    return str(tmp_path / "base")


def _help_by_flag(text: str) -> dict[str, str]:
    """{--flag: its help, whitespace removed} from argparse's --help output (wrapping differs by width)."""
    out, flag = {}, None
    for line in text.split("options:", 1)[1].splitlines():
        match = re.match(r"  (-[-\w]+)(?:, --[-\w]+)?(?: [A-Z_={[.][^ ]*)*(?:  +(.*))?$", line)
        if match:
            flag = match.group(1)
            out[flag] = match.group(2) or ""
        elif flag and line.startswith(" " * 10):
            out[flag] += line
    return {k: re.sub(r"\s+", "", v) for k, v in out.items()}


def _actual_default(path: str):
    """The value ``AdaptRunConfig`` really starts from at ``path`` (its factories run), not the
    nested class's own default: what a run gets when the flag is left out. MISSING where the
    field has no plain default (required, or made by a factory)."""
    from agentic_vla.config import config_field
    from flows.adapt_config import AdaptRunConfig

    leaf = config_field(AdaptRunConfig, path)
    if leaf.default is dataclasses.MISSING:
        return dataclasses.MISSING
    head, *rest = path.split(".")
    top = next(f for f in dataclasses.fields(AdaptRunConfig) if f.name == head)
    value = top.default if top.default_factory is dataclasses.MISSING else top.default_factory()
    for part in rest:
        if value is None:  # e.g. the default explorer has no VLM client: the flag's own default applies
            return leaf.default
        value = getattr(value, part)
    return value


def test_adapt_help_is_the_adaptrunconfig_field_docs(capsys):
    from agentic_vla.cli._options import UNSET
    from agentic_vla.cli.adapt_cmd import options
    from agentic_vla.config import field_doc

    with pytest.raises(SystemExit):
        main(["adapt", "--help"])
    shown = _help_by_flag(capsys.readouterr().out)
    cls, opts = options()
    assert {o.option_string for o in opts} | {"-h", "--port"} == set(shown)
    for option in opts:
        doc = field_doc(cls, option.doc or option.path)
        assert doc, f"{option.path} has no field doc"
        expected = doc
        default = _actual_default(option.path)
        if option.const is UNSET and default not in (None, "", dataclasses.MISSING) and not isinstance(default, bool):
            expected += f" (default: {default})"
        assert shown[option.option_string] == re.sub(r"\s+", "", expected), option.option_string


def test_every_adaptrunconfig_field_is_documented_and_reachable():
    from agentic_vla.cli.adapt_cmd import options
    from agentic_vla.config import field_docs
    from flows.adapt_config import AdaptRunConfig

    docs = field_docs(AdaptRunConfig)
    assert all(docs.values()), [name for name, doc in docs.items() if not doc]
    _, opts = options()
    reached = {o.path.split(".")[0] for o in opts}
    assert reached == {f.name for f in dataclasses.fields(AdaptRunConfig)}  # a new field shows up or fails here


def test_adapt_without_options_is_the_dataclass_defaults(base, tmp_path):
    """The CLI holds no default of its own: left out, every option is AdaptRunConfig's default."""
    from agentic_vla.cli.adapt_cmd import config_from_args
    from flows.adapt_config import AdaptRunConfig

    run_dir = str(tmp_path / "run")
    args = build_parser().parse_args(["adapt", "--task", TASK, "--base", base, "--run-dir", run_dir])
    assert config_from_args(args).to_dict() == AdaptRunConfig(task=TASK, base_checkpoint=base, run_dir=run_dir).to_dict()
    from agentic_vla.rollout import default_workers

    assert config_from_args(args).workers == default_workers()  # one per core, in the CLI and the dataclass


def test_nested_and_renamed_flags_reach_their_fields(base):
    from agentic_vla.cli.adapt_cmd import config_from_args

    def parse(*extra):
        return config_from_args(build_parser().parse_args(["adapt", "--task", TASK, "--base", base, *extra]))

    config = parse("--group-size", "2", "--batch-size", "4", "--reward", "binary", "--no-em", "--no-eval-before",
                   "--critic-option", "lift_height=0.05", "--critic-option", "use_text_encoder=false",
                   "--workers", "0", "--k", "5")
    assert (config.grpo.group_size, config.grpo.batch_size, config.reward.kind) == (2, 4, "binary")
    assert not config.use_memory and not config.eval_before and config.workers == 0 and config.k == 5
    assert config.critic.options == {"lift_height": 0.05, "use_text_encoder": False}
    vlm = parse("--explorer", "vlm", "--vlm-model", "qwen3-vl", "--api-key-env", "MY_KEY")
    assert vlm.explorer.client.timeout_s == 5.0 and vlm.decomposer.api_key_env == "MY_KEY"
    assert parse("--vlm-model", "ignored").explorer.client is None  # server settings mean nothing to the scene critic
    assert parse("--explorer", "vlm", "--no-lge").explorer is None


def test_a_bad_value_is_one_line_naming_the_field_and_exit_2(base, tmp_path, capsys):
    assert main(["adapt", "--task", TASK, "--base", base, "--iterations", "0", "--run-dir", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: AdaptRunConfig.iterations must be a positive integer, got 0: set it to 1 or more"


def test_lists_come_from_their_single_definition():
    from agentic_vla.cli import adapt_cmd, bench_cmd
    from agentic_vla.rl.rewards import REWARD_KINDS
    from ops.bench.protocols.base import PROTOCOLS

    assert adapt_cmd.REWARDS == list(REWARD_KINDS)
    assert tuple(bench_cmd.ORDER) == PROTOCOLS


def test_top_level_help_imports_no_config():
    """Options are built for the command being parsed only: `agentic-vla --help` must not pay torch."""
    code = ("import sys\nfrom agentic_vla.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(__import__('json').dumps(sorted(m for m in ('torch', 'flows.adapt_config') if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True).stdout
    assert json.loads(out.strip().splitlines()[-1]) == []


@pytest.mark.parametrize("command", ["sft", "demo", "evaluate"])
def test_help_is_the_field_docs_and_leaving_options_out_is_the_dataclass_defaults(command, base, capsys, tmp_path):
    import importlib

    from agentic_vla.cli._options import UNSET
    from agentic_vla.config import config_field, field_doc

    module = importlib.import_module(f"agentic_vla.cli.{command}_cmd")
    with pytest.raises(SystemExit):
        main([command, "--help"])
    shown = _help_by_flag(capsys.readouterr().out)
    cls, opts = module.options()
    for option in opts:
        default = config_field(cls, option.path).default
        expected = field_doc(cls, option.doc or option.path)
        assert expected, f"{cls.__name__}.{option.path} has no field doc"
        if option.const is UNSET and default not in (None, "", dataclasses.MISSING) and not isinstance(default, bool):
            expected += f" (default: {default})"
        assert shown[option.option_string] == re.sub(r"\s+", "", expected), option.option_string
    required = {"sft": (["--task", TASK], {"tasks": [TASK]}), "demo": ([], {}),
                "evaluate": (["--checkpoint", base, "--task", TASK], {"checkpoints": [base], "tasks": [TASK]})}
    flags, kwargs = required[command]
    args = build_parser().parse_args([command, *flags, "--run-dir", str(tmp_path)])
    assert module.config_from_args(args).to_dict() == cls(run_dir=str(tmp_path), **kwargs).to_dict()


def test_sft_policy_option_takes_a_json_object_or_a_file(tmp_path, capsys):
    from agentic_vla.cli import sft_cmd

    parser = build_parser()
    config = sft_cmd.config_from_args(parser.parse_args(["sft", "--task", TASK, "--policy", '{"type": "hf_vla", "base_path": "/m"}']))
    assert config.policy == {"type": "hf_vla", "base_path": "/m"}
    (tmp_path / "policy.json").write_text(json.dumps({"d_model": 64}))
    config = sft_cmd.config_from_args(parser.parse_args(["sft", "--task", TASK, "--policy", str(tmp_path / "policy.json")]))
    assert config.policy["d_model"] == 64
    assert main(["sft", "--task", TASK, "--policy", "[1, 2]"]) == 2
    assert capsys.readouterr().err.strip().count("\n") == 0  # one line


def test_sft_dagger_flags_fill_the_dagger_config_and_steps_alone_is_refused():
    from agentic_vla.cli.sft_cmd import config_from_args
    from agentic_vla.errors import ConfigError
    from agentic_vla.policy.dagger import DAggerConfig

    def parse(*extra):
        return config_from_args(build_parser().parse_args(["sft", "--task", "robosuite/lift", *extra]))

    assert parse().dagger is None  # off unless asked for: the demo count stays the regime knob
    config = parse("--dagger-rounds", "2", "--dagger-steps", "3000")
    assert config.dagger == {**DAggerConfig().to_dict(), "rounds": 2, "steps_per_round": 3000}
    assert parse("--dagger-rounds", "1").dagger["steps_per_round"] == DAggerConfig().steps_per_round
    with pytest.raises(ConfigError, match="--dagger-rounds"):
        parse("--dagger-steps", "3000")
    assert parse("--dagger-rounds", "1", "--dagger-fresh").dagger["start_states"] == "fresh"
    assert config.dagger["start_states"] == "demos"
    with pytest.raises(ConfigError, match="--dagger-fresh changes the DAgger rounds"):
        parse("--dagger-fresh")


def test_sft_train_options_reach_the_train_config():
    from agentic_vla.cli.sft_cmd import config_from_args

    args = build_parser().parse_args(["sft", "--task", TASK, "--position-noise", "0", "--history-dropout", "0.5"])
    train = config_from_args(args).train
    assert (train.position_noise, train.history_dropout) == (0.0, 0.5)
