"""The lever study's variants are valid run configs and its table reports Wilson intervals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipeline.demos.hdf5 import write_demo_file
from pipeline.demos.types import default_meta
from pipeline.protocols import apply_overrides, get_protocol
from tests.factories import load_benchmark, make_demo


@pytest.fixture(scope="module")
def levers():
    return load_benchmark("policy_levers")


def test_every_variant_is_a_valid_config(levers):
    base = get_protocol("paper", "libero_object")
    for name, variant in levers.VARIANTS.items():
        cfg = apply_overrides(base, variant.overrides)  # unknown keys would raise
        for section, fields in variant.overrides.items():
            for key, value in fields.items():
                assert getattr(getattr(cfg, section), key) == value, name
        assert variant.demos and variant.n_aug >= 0


def test_table_rows_carry_intervals(levers):
    row = dict(variant="base", task=1, seed=1, n_demos=30, epochs=30, successes=12, episodes=20,
               final_loss=-20.0, train_s=600.0, rollout_s=400.0)
    text = levers.table([row])
    assert "12/20 (60%)" in text and "39-78%" in text


def test_demo_sets_parse_named_and_default(levers):
    sets = levers.parse_demo_sets(["data/a", "dart=data/b"])
    assert sets == {"clean": Path("data/a"), "dart": Path("data/b")}


def test_norm_ee_pos_pins_the_current_default_setup(levers):
    # docs/policy.md reports norm_ee_pos as "the default set-up"; if the defaults move, this
    # fails and the docs (and the variants built on NORM_EE_POS) need a new name.
    default = get_protocol("paper", "libero_object").policy
    for key, value in levers.NORM_EE_POS.items():
        assert getattr(default, key) == value, key


def test_paired_rows_pair_by_init_state_and_pool(levers):
    def row(variant, task, seed, solved, inits=None):
        r = dict(variant=variant, task=task, seed=seed, epochs=30, episodes=4, success_inits=solved)
        if inits is not None:
            r["episode_inits"] = inits
        return r

    rows = [
        row("norm_ee_pos", 1, 2, [30], inits=[30, 31, 32, 33]),
        row("norm_ee_pos_dart", 1, 2, [31, 32, 33], inits=[33, 32, 31, 30]),  # order does not matter
        row("norm_ee_pos", 3, 2, [30, 31, 32, 33]),  # no episode_inits: the deployment init states 30..33
        row("norm_ee_pos_dart", 3, 2, [30, 31, 32]),
        row("norm_ee_pos_dart", 4, 2, [30]),  # no baseline run: not paired
    ]
    pairs = levers.paired_rows(rows, "norm_ee_pos", "norm_ee_pos_dart")
    assert [(p["task"], p["seed"]) for p in pairs] == [("1", "2"), ("3", "2"), ("all", "all")]
    first, second, pooled = pairs
    assert (first["b"], first["c"], first["diff"]) == (3, 1, 0.5)  # 31-33 gained, 30 lost
    assert (second["b"], second["c"], second["diff"]) == (0, 1, -0.25)
    assert (pooled["n"], pooled["b"], pooled["c"], pooled["variant_successes"], pooled["base_successes"]) == (8, 3, 2, 6, 5)
    text = levers.paired_table(rows, "norm_ee_pos", "norm_ee_pos_dart")
    assert "| 1 | 2 | 1/4 | 3/4 | +50 |" in text


@pytest.mark.parametrize(("demo_set", "noise", "ok"), [("clean", 0.0, True), ("clean", 0.1, False), ("dart", 0.1, True),
                                                     ("dart", 0.0, False), ("mine", 0.3, True)])
def test_a_demo_set_name_must_match_the_noise_its_files_were_made_with(levers, tmp_path, demo_set, noise, ok):
    demo = make_demo(np.random.default_rng(0), 4, task_name="pick_up_the_cream_cheese_and_place_it_in_the_basket",
                     suite="libero_object")
    path = levers.demo_file(tmp_path, "libero_object", 1)
    path.parent.mkdir(parents=True)
    write_demo_file(path, [demo], default_meta([demo], generation={"dart_noise_std": noise}))
    if ok:
        assert levers.demo_noise(path, demo_set) == noise
    else:
        with pytest.raises(SystemExit, match="dart-noise 0|dart=DIR"):
            levers.demo_noise(path, demo_set)


def test_a_missing_demo_file_is_a_clear_error(levers, tmp_path):
    with pytest.raises(SystemExit, match="run `lifelong generate` first"):
        levers.demo_noise(tmp_path / "nope.hdf5", "clean")
