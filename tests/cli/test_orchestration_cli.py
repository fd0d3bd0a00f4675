"""The ``lifelong`` console script: every module's commands are wired, --help works, errors are clean."""

from __future__ import annotations

import json

import pytest

from pipeline.cli.app import COMMAND_MODULES, build_parser, main

COMMANDS = {"generate", "ingest", "train", "review", "report", "memory", "protocols", "suites"}


def subcommands(parser) -> dict:
    action = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    return action.choices


def test_every_command_module_is_wired():
    parser, missing = build_parser()
    assert missing == [], f"modules without add_cli: {missing}"
    assert set(subcommands(parser)) == COMMANDS
    assert set(subcommands(subcommands(parser)["memory"])) == {"sql", "stats", "convert"}
    assert len(COMMAND_MODULES) == 6


@pytest.mark.parametrize("argv", [[c] for c in sorted(COMMANDS)] + [["memory", "sql"], ["memory", "stats"],
                                                                   ["memory", "convert"]])
def test_help_of_each_command_explains_its_options(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([*argv, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: lifelong {' '.join(argv)}") and "-h, --help" in out
    if argv[0] not in ("memory", "generate") or len(argv) > 1:
        assert "--" in out.split("options:")[-1]


def test_protocols_command_prints_the_config_the_flows_use(capsys):
    from flows.common import flow_config

    assert main(["protocols", "--protocol", "cpu", "--suite", "libero_goal", "--set", "train.n_epochs=3"]) == 0
    from pipeline.core.config import RunConfig

    printed = RunConfig.from_dict(json.loads(capsys.readouterr().out))
    assert printed == flow_config("libero_goal", "cpu", {"train": {"n_epochs": 3}})
    assert printed.train.n_epochs == 3 and printed.suite == "libero_goal" and printed.protocol == "cpu"


def test_project_errors_are_printed_without_a_traceback(tmp_path, capsys):
    status = main(["memory", "stats", "--store", str(tmp_path / "absent")])
    err = capsys.readouterr().err
    assert status == 1 and "absent" in err and "Traceback" not in err


def test_unexpected_errors_are_one_line_and_debug_shows_the_traceback(tmp_path, capsys, monkeypatch):
    import pipeline.cli.memory

    def broken(args):
        raise RuntimeError("deep failure\n  with a second line")

    monkeypatch.setattr(pipeline.cli.memory, "run_stats_cli", broken)
    assert main(["memory", "stats", "--store", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "RuntimeError: deep failure | with a second line" in err and "--debug" in err
    with pytest.raises(RuntimeError, match="deep failure"):
        main(["--debug", "memory", "stats", "--store", str(tmp_path)])


def test_no_command_prints_help(capsys):
    assert main([]) == 2
    assert "COMMAND" in capsys.readouterr().out


def test_review_takes_the_memory_of_a_named_run_for_a_copied_checkpoint(tmp_path, capsys, monkeypatch):
    import torch

    import pipeline.cli.review
    from pipeline.lifelong.checkpoint import FORMAT

    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    torch.save({"format": FORMAT, "lifelong": {"memory_ids": ["demo-b", "demo-a"]}}, run / "checkpoints" / "resume.pt")
    seen = {}

    def fake_review_run(checkpoint, store, cfg, **kwargs):
        seen.update(kwargs, checkpoint=checkpoint)
        return []

    monkeypatch.setattr(pipeline.cli.review, "review_run", fake_review_run)
    monkeypatch.setattr(pipeline.cli.review.MemoryStore, "open", classmethod(lambda cls, *a, **k: object()))
    args = ["review", "--protocol", "smoke", "--root", str(tmp_path), "--checkpoint", str(tmp_path / "deployed.pt")]
    assert main(args + ["--memory-of", str(run)]) == 0
    assert seen["memory_ids"] == ["demo-a", "demo-b"] and seen["checkpoint"] == str(tmp_path / "deployed.pt")
    assert main(args) == 0 and seen["memory_ids"] is None  # default: the run beside the checkpoint
    assert main(args + ["--memory-of", str(tmp_path / "nowhere")]) == 1
    err = capsys.readouterr().err
    assert "nowhere" in err and "no lifelong run there" in err and "Traceback" not in err
