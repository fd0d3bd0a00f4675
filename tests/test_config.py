from __future__ import annotations

import pytest

from pipeline.core.config import RunConfig
from pipeline.core.errors import InitStateOutOfRangeError, UnknownSuiteError, UnknownTaskError
from pipeline.core.provenance import write_provenance
from pipeline.core.registry import Registry
from pipeline.sim import suites


def test_config_round_trip_keeps_paper_defaults(tmp_path):
    cfg = RunConfig()
    assert cfg.train.batch_size == 32 and cfg.train.lr == 1e-4 and cfg.train.n_epochs == 50
    assert cfg.review.k == 8 and cfg.review.pad == 15 and cfg.review.clip_max == 2.0
    assert cfg.review.alphas("libero_goal") == (0.5, 1.0)
    path = tmp_path / "cfg.json"
    path.write_text(cfg.to_json())
    assert RunConfig.from_json(path) == cfg


def test_config_refuses_unknown_fields():
    with pytest.raises(ValueError, match="lrr"):
        RunConfig.from_dict({"train": {"lrr": 1.0}})


def test_train_and_deploy_init_states_are_disjoint():
    cfg = RunConfig()
    train = set(cfg.env.train_init_states(50))
    assert train and not train & set(cfg.env.deploy_init_states)
    assert len(train) + len(cfg.env.deploy_init_states) == 50


def test_provenance_records_config_and_versions(tmp_path):
    path = write_provenance(tmp_path, RunConfig(seed=21), {"image_encoder_id": "x"})
    text = path.read_text()
    assert '"seed": 21' in text and '"torch"' in text and '"image_encoder_id": "x"' in text


def test_registry_names_what_exists():
    reg: Registry[int] = Registry("widget")
    reg.register("a")(1)
    assert reg.get("a") == 1
    with pytest.raises(KeyError, match="unknown widget 'b'; known: a"):
        reg.get("b")


def test_suites_come_from_the_package():
    assert [len(suites.list_tasks(s)) for s in suites.SUITES] == [10, 10, 10, 20]
    ds = suites.list_tasks("libero_different_scenes")
    assert ds[0].name == "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet"
    assert suites.load_init_states(ds[0]).shape[0] == 50


def test_every_installed_libero_benchmark_is_a_suite_with_tasks_by_index_or_name():
    names = suites.known_suites()
    assert names[:4] == suites.SUITES and {"libero_90", "libero_10", "libero_object_swap"} <= set(names)
    ninety = suites.list_tasks("libero_90")
    assert len(ninety) == 90 and all(t.suite == "libero_90" and t.index == i for i, t in enumerate(ninety))
    name = "KITCHEN_SCENE3_turn_on_the_stove"
    assert suites.get_task("libero_90", name).index == suites.resolve_tasks("libero_90", [name])[0]
    assert suites.resolve_tasks("libero_90", ["3", 5, name]) == [3, 5, suites.get_task("libero_90", name).index]
    assert suites.load_init_states(suites.get_task("libero_10", 0)).shape[0] == 50
    # the paper's suites seed demos as they always did; every other suite gets a stable index of its own
    assert [suites.suite_seed_index(s) for s in suites.SUITES] == [0, 1, 2, 3]
    assert suites.suite_seed_index("libero_90") == suites.suite_seed_index("libero_90") != suites.suite_seed_index("libero_10")
    with pytest.raises(UnknownSuiteError, match="no tasks"):
        suites.list_tasks("libero_100")  # broken in the installed package: said so, not an empty suite


def test_suites_without_a_paper_value_follow_conventions():
    from pipeline.core.config import LIBERO_EVAL_MAX_STEPS, EnvConfig, ReviewConfig

    env, review = EnvConfig(), ReviewConfig()
    assert env.step_cap("libero_object") == 280 and env.step_cap("libero_90") == LIBERO_EVAL_MAX_STEPS == 600
    assert review.alphas("libero_goal_swap") == review.alphas("libero_goal") == (0.5, 1.0)
    assert review.alphas("libero_90") == review.alphas("libero_different_scenes")
    assert review.alphas("libero_10") == (1.0, 1.0)


def test_suite_errors_name_the_problem():
    with pytest.raises(UnknownSuiteError, match="libero_nope"):
        suites.list_tasks("libero_nope")
    with pytest.raises(UnknownTaskError, match="index 10"):
        suites.get_task("libero_object", 10)
    with pytest.raises(UnknownTaskError, match="no task named"):
        suites.get_task("libero_object", "fly_to_the_moon")
    with pytest.raises(UnknownTaskError, match="similar: pick_up_the_ketchup"):
        suites.get_task("libero_object", "ketchup")
    with pytest.raises(UnknownSuiteError, match="paper's suites.*`lifelong suites` lists them"):
        suites.check_suite("libero_9")
    with pytest.raises(InitStateOutOfRangeError, match="0..49; got 50"):
        suites.get_init_state(suites.get_task("libero_object", 0), 50)
