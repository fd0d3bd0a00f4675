"""Protocols: paper is the config's defaults; reduced protocols only change counts and paths."""

from __future__ import annotations

import argparse

import pytest

from pipeline.core.config import RunConfig
from pipeline.core.errors import UnknownNameError, UnknownSuiteError
from pipeline.lifelong.algos.ewc import EWCConfig
from pipeline.sim.suites import get_task
from pipeline.protocols import (
    add_config_arguments,
    apply_overrides,
    config_from_args,
    PAPER_N_AUG,
    get_protocol,
    parse_overrides,
    protocol_names,
)


def test_paper_protocol_is_the_papers_defaults():
    cfg = get_protocol("paper", "libero_goal")
    default = RunConfig()
    assert cfg.suite == "libero_goal" and cfg.protocol == "paper"
    for section in ("env", "demos", "policy", "train", "review", "encoder"):
        a, b = getattr(cfg, section).__dict__.copy(), getattr(default, section).__dict__.copy()
        a.pop("out_dir", None), b.pop("out_dir", None)
        assert a == b, section
    assert cfg.tasks is None and cfg.seeds == [1, 21, 42]
    assert cfg.store.n_aug == PAPER_N_AUG > 0  # the paper trains with augmentation
    for name in protocol_names():  # no protocol changes an algorithm's parameters
        assert get_protocol(name, "libero_goal").algorithms == default.algorithms, name


def test_overrides_reach_the_algorithm_sections_in_either_layout():
    cfg = get_protocol("smoke", "libero_object")
    out = apply_overrides(cfg, parse_overrides(["algorithms.ewc.lambda_=100", "algorithms.packnet.post_prune_epochs=1"]))
    assert out.algorithm_config("ewc") == EWCConfig(lambda_=100, gamma=0.9)
    assert out.algorithm_config("packnet").post_prune_epochs == 1
    flat = apply_overrides(cfg, parse_overrides(["train.ewc_lambda=100", "train.packnet_post_prune_epochs=1"]))
    assert flat == out
    with pytest.raises(ValueError, match=r"algorithms.ewc.gamma must be in \[0, 1\]"):
        apply_overrides(cfg, {"algorithms": {"ewc": {"gamma": 3}}})
    with pytest.raises(ValueError, match="review.weighting must be one of rwla, rula"):
        apply_overrides(cfg, {"review": {"weighting": "uniform"}})


def test_cpu_powered_is_sized_for_the_power_calculation():
    cfg = get_protocol("cpu_powered", "libero_object")
    paired = len(cfg.tasks) * len(cfg.seeds) * cfg.review.n_test_episodes
    assert paired >= 235 and cfg.review.test_base  # half-width <= 7 points up to 30 % discordant pairs
    assert cfg.seeds == [1, 21, 42] and cfg.store.n_memory_per_stage == 8 and cfg.demos.dart_noise_std > 0


def test_quickstart_trains_the_papers_policy_and_reviews_with_paired_tests():
    """The main job must show a working policy: the paper's architecture (not the smoke test's
    1-layer one), more than a handful of demos, and base + adapted tests on the same init states."""
    cfg = get_protocol("quickstart", "libero_object")
    assert cfg.policy == RunConfig().policy
    assert cfg.demos.n_demos_per_task >= 10 and cfg.demos.dart_noise_std > 0 and len(cfg.tasks) == 2
    assert cfg.review.test_base and cfg.review.n_test_episodes >= cfg.review.n_review_rollouts
    # its demos, memory and rollouts share one render profile: they are all made by this config
    assert cfg.env.render_profile == "lowpoly"


def test_protocols_write_to_separate_places():
    dirs = {name: get_protocol(name, "libero_object", root="/x") for name in protocol_names()}
    assert {"paper", "cpu", "smoke", "quickstart"} <= set(dirs)
    for attr in ("run_dir",):
        assert len({getattr(c, attr) for c in dirs.values()}) == len(dirs)
    assert len({c.store.uri for c in dirs.values()}) == len(dirs)
    assert len({c.demos.out_dir for c in dirs.values()}) == len(dirs)
    assert dirs["cpu"].store.uri == "/x/data/cpu/memory"
    assert dirs["cpu"].run_dir == "/x/runs/cpu/libero_object"


def test_reduced_protocols_are_smaller_and_keep_train_and_test_apart():
    paper, cpu, smoke = (get_protocol(n, "libero_object") for n in ("paper", "cpu", "smoke"))
    episodes = lambda c: c.review.n_review_rollouts + c.review.n_test_episodes * (2 if c.review.test_base else 1)
    assert episodes(smoke) < episodes(cpu) < episodes(paper)
    assert smoke.demos.n_demos_per_task < cpu.demos.n_demos_per_task < paper.demos.n_demos_per_task
    assert cpu.review.test_base, "ER vs ER-RWLA is measured paired on the same init states"
    # Test episodes come from the reserved deployment init states, which demos never use.
    for c in (paper, cpu, smoke):
        assert c.review.n_test_episodes <= len(c.env.deploy_init_states)
        assert c.demos.n_demos_per_task <= len(c.env.train_init_states(50))
    # cpu keeps the paper's hyperparameters and step caps; only counts change.
    assert cpu.policy == paper.policy and cpu.env.step_caps == paper.env.step_caps
    assert cpu.train.lr == paper.train.lr and cpu.review.k == paper.review.k


def test_unknown_protocol_and_suite_raise_named_errors():
    with pytest.raises(UnknownNameError, match="'gpu'.*cpu, cpu_powered, paper, quickstart, smoke"):
        get_protocol("gpu", "libero_object")
    with pytest.raises(UnknownSuiteError, match="libero_9'"):
        get_protocol("smoke", "libero_9")
    assert get_protocol("smoke", "libero_90").suite == "libero_90"  # any installed LIBERO benchmark


def test_overrides_merge_nested_fields_and_refuse_typos():
    cfg = get_protocol("smoke", "libero_object")
    out = apply_overrides(cfg, {"train": {"n_epochs": 7}, "tasks": [0, 3], "env": {"step_caps": {"libero_object": 9}}})
    assert out.train.n_epochs == 7 and out.tasks == [0, 3] and out.env.step_caps == {"libero_object": 9}
    assert out.train.lr == cfg.train.lr and cfg.train.n_epochs == 1, "the input is not modified"
    with pytest.raises(ValueError, match="train.n_epoch"):
        apply_overrides(cfg, {"train": {"n_epoch": 7}})


def test_cli_arguments_build_the_same_config_as_the_flows():
    parser = argparse.ArgumentParser()
    add_config_arguments(parser)
    args = parser.parse_args(["--protocol", "cpu", "--suite", "libero_goal", "--set", "train.n_epochs=3",
                              "--set", "run_dir=runs/x", "--set", "tasks=[1]"])
    cfg = config_from_args(args)
    assert cfg.protocol == "cpu" and cfg.suite == "libero_goal" and cfg.train.n_epochs == 3
    assert cfg.run_dir == "runs/x" and cfg.tasks == [1]
    # tasks by LIBERO name, on any installed benchmark: the config records their indices
    args = parser.parse_args(["--suite", "libero_90", "--set", 'tasks=["KITCHEN_SCENE3_turn_on_the_stove", 0]'])
    assert config_from_args(args).tasks == [get_task("libero_90", "KITCHEN_SCENE3_turn_on_the_stove").index, 0]
    assert parse_overrides(["a.b.c=1"]) == {"a": {"b": {"c": 1}}}
    with pytest.raises(ValueError, match="FIELD=VALUE"):
        parse_overrides(["train.n_epochs"])
