from __future__ import annotations

import dataclasses
import json

import pytest

from pipeline.core.algorithm_config import ALGORITHM_CONFIGS, FLAT_TRAIN_FIELDS, upgrade_layout
from pipeline.core.config import (
    ADAPT_STARTS,
    BAND_REFERENCES,
    RETRIEVAL_DISTANCES,
    WEIGHT_NORMS,
    WEIGHTING_MODES,
    LIBERO_EVAL_MAX_STEPS,
    EnvConfig,
    PolicyConfig,
    ReviewConfig,
    RunConfig,
    TrainConfig,
)
from pipeline.core.errors import InitStateOutOfRangeError, UnknownSuiteError, UnknownTaskError, ValidationError
from pipeline.core.modes import (
    AdaptStart,
    BandReference,
    EdcFeatures,
    Head,
    Inference,
    InputNormalization,
    RetrievalDistance,
    Tokenization,
    WeightNorm,
    Weighting,
)
from pipeline.core.provenance import write_provenance
from pipeline.core.registry import Registry
from pipeline.lifelong.algos import ALGORITHMS
from pipeline.lifelong.algos.ewc import EWCConfig
from pipeline.lifelong.algos.packnet import PackNetConfig
from pipeline.review.weighting import EDC_FEATURES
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


# ---- per-algorithm sections ---------------------------------------------------------------------


def flat_layout(data: dict) -> dict:
    """A RunConfig dict as written before the per-algorithm sections (EWC/PackNet fields in train)."""
    data = {**data, "train": dict(data["train"])}
    sections = data.pop("algorithms")
    for old, (algo, name) in FLAT_TRAIN_FIELDS.items():
        data["train"][old] = sections[algo][name]
    return data


def test_algorithm_sections_keep_the_paper_defaults_and_write_the_new_layout():
    cfg = RunConfig()
    assert cfg.algorithm_config("ewc") == EWCConfig(lambda_=5e4, gamma=0.9)
    assert cfg.algorithm_config("packnet") == PackNetConfig(prune_ratio=0.75, post_prune_epochs=None)
    assert cfg.algorithm_config("er") is None
    data = json.loads(cfg.to_json())
    assert data["algorithms"] == {"ewc": {"lambda_": 50000.0, "gamma": 0.9},
                                  "packnet": {"prune_ratio": 0.75, "post_prune_epochs": None}}
    assert not set(data["train"]) & set(FLAT_TRAIN_FIELDS)


def test_old_flat_config_json_loads_to_the_same_values(tmp_path):
    cfg = RunConfig()
    cfg.algorithms["ewc"] = EWCConfig(lambda_=1e3, gamma=0.5)
    cfg.algorithms["packnet"] = PackNetConfig(prune_ratio=0.5, post_prune_epochs=2)
    old = flat_layout(cfg.to_dict())
    assert old["train"]["ewc_lambda"] == 1e3 and "algorithms" not in old
    path = tmp_path / "config.json"
    path.write_text(json.dumps(old))
    loaded = RunConfig.from_json(path)
    assert loaded == cfg and loaded.to_dict() == cfg.to_dict()
    # The paper's defaults written the old way load to the defaults.
    assert RunConfig.from_dict(flat_layout(RunConfig().to_dict())) == RunConfig()
    # A value given both ways must agree.
    both = {**old, "algorithms": {"ewc": {"gamma": 0.7}}}
    with pytest.raises(ValidationError, match="train.ewc_gamma = 0.5 and algorithms.ewc.gamma = 0.7 disagree"):
        RunConfig.from_dict(both)
    assert upgrade_layout(cfg.to_dict()) == cfg.to_dict()


def test_invalid_algorithm_parameters_fail_when_the_config_is_built():
    with pytest.raises(ValidationError, match=r"algorithms.ewc.gamma must be in \[0, 1\]; got 1.5"):
        RunConfig.from_dict({"algorithms": {"ewc": {"gamma": 1.5}}})
    with pytest.raises(ValidationError, match=r"algorithms.ewc.gamma must be in \[0, 1\]"):
        RunConfig.from_dict({"train": {"ewc_gamma": 1.5}})  # the flat layout too
    with pytest.raises(ValidationError, match="algorithms.ewc.lambda_ must be >= 0"):
        EWCConfig(lambda_=-1.0)
    with pytest.raises(ValidationError, match=r"algorithms.packnet.prune_ratio must be in \[0, 1\]"):
        PackNetConfig(prune_ratio=1.5)
    with pytest.raises(ValidationError, match="algorithms.packnet.post_prune_epochs must be null or >= 0"):
        RunConfig(algorithms={"packnet": {"post_prune_epochs": -1}})
    with pytest.raises(ValidationError, match=r"unknown EWCConfig field\(s\) of algorithms.ewc: \['lamda'\]"):
        RunConfig.from_dict({"algorithms": {"ewc": {"lamda": 1.0}}})
    with pytest.raises(ValidationError, match=r"section\(s\) \['ewcc'\] of no algorithm with parameters; known: ewc"):
        RunConfig.from_dict({"algorithms": {"ewcc": {}}})
    assert not {f.name for f in dataclasses.fields(TrainConfig)} & set(FLAT_TRAIN_FIELDS)  # the new layout only


def test_a_section_whose_algorithm_is_not_registered_stays_as_given(monkeypatch):
    """core cannot import the algorithms: a process that has not imported them keeps the section
    as plain data, and a process that has builds and validates it."""
    monkeypatch.setattr(ALGORITHM_CONFIGS, "_entries", {})
    cfg = RunConfig.from_dict({"algorithms": {"ewc": {"gamma": 0.5}}})
    assert cfg.algorithms == {"ewc": {"gamma": 0.5}} and cfg.to_dict()["algorithms"] == {"ewc": {"gamma": 0.5}}
    monkeypatch.undo()
    assert cfg.algorithm_config("ewc") == EWCConfig(gamma=0.5)
    assert cfg.to_dict()["algorithms"]["ewc"] == {"lambda_": 50000.0, "gamma": 0.5}


def test_each_algorithm_with_parameters_registers_its_config_under_its_name():
    with_params = {name: ALGORITHMS.get(name).config_class for name in ALGORITHMS.names()
                   if ALGORITHMS.get(name).config_class is not None}
    assert with_params == {"ewc": EWCConfig, "packnet": PackNetConfig}
    assert {name: ALGORITHM_CONFIGS.get(name) for name in ALGORITHM_CONFIGS.names()} == with_params


# ---- modes --------------------------------------------------------------------------------------


MODE_FIELDS = {
    ("policy", "tokenization"): Tokenization, ("policy", "input_normalization"): InputNormalization,
    ("policy", "head"): Head, ("policy", "inference"): Inference,
    ("review", "weighting"): Weighting, ("review", "retrieval_distance"): RetrievalDistance,
    ("review", "band_reference"): BandReference, ("review", "edc_features"): EdcFeatures,
    ("review", "weight_norm"): WeightNorm, ("review", "adapt_start"): AdaptStart,
    ("review", "rollout_inference"): Inference,
}


def test_mode_fields_are_enums_that_read_and_write_as_their_strings():
    cfg = RunConfig()
    found = {(section, name): mode for section in ("policy", "review")
             for name, (mode, _) in type(getattr(cfg, section)).mode_fields().items()}
    assert found == MODE_FIELDS
    assert cfg.review.weighting == "rwla" and isinstance(cfg.review.weighting, Weighting)
    assert f"{cfg.review.adapt_start}" == str(cfg.review.adapt_start) == "low_lr"
    assert repr(cfg.policy.head) == "'gmm'" and {"gmm": 1}[cfg.policy.head] == 1
    assert json.dumps({"w": cfg.review.weighting}) == '{"w": "rwla"}'
    data = cfg.to_dict()
    assert type(data["review"]["weighting"]) is str and type(data["policy"]["inference"]) is str
    loaded = RunConfig.from_dict({"review": {"weighting": "rula", "rollout_inference": "sample"}})
    assert loaded.review.weighting is Weighting.RULA and loaded.review.rollout_inference is Inference.SAMPLE
    assert RunConfig().review.rollout_inference is None
    assert ADAPT_STARTS == ("fresh", "warmup", "low_lr", "prewarmed", "carried")
    assert all(type(v) is str for v in ADAPT_STARTS + WEIGHTING_MODES + BAND_REFERENCES + WEIGHT_NORMS)
    assert RETRIEVAL_DISTANCES == ("paper", "scaled")


def test_an_invalid_mode_fails_at_construction_listing_the_allowed_values():
    cases = [
        (lambda: RunConfig.from_dict({"review": {"weighting": "selective"}}),
         "review.weighting must be one of rwla, rula; got 'selective'"),
        (lambda: ReviewConfig(adapt_start="hot"),
         "review.adapt_start must be one of fresh, warmup, low_lr, prewarmed, carried; got 'hot'"),
        (lambda: dataclasses.replace(ReviewConfig(), edc_features="wrist"),
         "review.edc_features must be one of agentview, agentview_std, agentview_rel, eye_in_hand, "
         "eye_in_hand_std, eye_in_hand_rel, both, both_rel; got 'wrist'"),
        (lambda: ReviewConfig(rollout_inference="greedy"),
         "review.rollout_inference must be null or one of mode, sample; got 'greedy'"),
        (lambda: PolicyConfig(tokenization="flat"), "policy.tokenization must be one of modality, concat; got 'flat'"),
        (lambda: PolicyConfig(head=None), "policy.head must be one of gmm, deterministic; got None"),
    ]
    for build, message in cases:
        with pytest.raises(ValidationError) as err:
            build()
        assert str(err.value) == message and "\n" not in str(err.value)
    cfg = RunConfig()
    with pytest.raises(ValidationError, match="review.weight_norm must be one of mean, l1; got 'l2'"):
        cfg.review.weight_norm = "l2"  # assignment after construction is checked too
    cfg.review.weight_norm = "l1"
    assert cfg.review.weight_norm is WeightNorm.L1


def test_edc_feature_modes_are_the_features_the_review_implements():
    assert sorted(EdcFeatures.values()) == EDC_FEATURES.names()
