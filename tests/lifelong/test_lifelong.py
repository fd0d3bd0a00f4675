"""The lifelong phase over a real LanceDB memory: stages, replay, checkpoints, resume, all six algorithms.

Embeddings are synthetic (random vectors with learnable actions) so that the tests take seconds; the
store, its arrival stages and its memory M are the real thing in a temp directory.
"""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest
import torch

from pipeline.cli.app import main
from pipeline.core.config import PolicyConfig, RunConfig, TrainConfig
from pipeline.core.errors import CheckpointError, EncoderMismatchError
from pipeline.lifelong.algos.packnet import PackNetConfig
from pipeline.lifelong.checkpoint import load_checkpoint, load_policy
from pipeline.lifelong.data import WindowDataset, synthetic_frame_arrays
from pipeline.lifelong.loop import evaluate_stage_checkpoints, run_lifelong
from store.memory import MemoryStore
from store.types import EncodedDemo

DIM = 16
DEMOS_PER_STAGE = 3


def encoded_demos(stage: int, gt_task: str, seed: int) -> list[EncodedDemo]:
    frames = synthetic_frame_arrays([10, 8, 12][:DEMOS_PER_STAGE], np.random.default_rng(seed),
                                    agentview_dim=DIM, eye_in_hand_dim=DIM, demo_prefix=f"s{stage}")
    demos = []
    for did, rows in frames.demo_slices().items():
        arrays = {
            "agentview_emb": frames.agentview[rows], "eye_in_hand_emb": frames.eye_in_hand[rows],
            "joint_states": frames.joint_states[rows], "gripper_states": frames.gripper_states[rows],
            "ee_pos": frames.ee_pos[rows], "ee_ori": frames.ee_ori[rows], "actions": frames.actions[rows],
        }
        digest = hashlib.sha256(b"".join(np.ascontiguousarray(a).tobytes() for a in arrays.values())).hexdigest()
        demos.append(EncodedDemo(
            content_hash=digest, description=f"do the thing {did}", language_emb=frames.language[did],
            stage=stage, source_file=f"synthetic_{stage}.hdf5", source_demo=did, suite="libero_object",
            gt_task=gt_task, image_encoder_id="synthetic-image", language_encoder_id="synthetic-language",
            **arrays,
        ))
    return demos


def build_store(uri, gt_tasks=("task_a", "task_b")) -> MemoryStore:
    store = MemoryStore.open(str(uri))
    for stage, gt in enumerate(gt_tasks):
        for demo in encoded_demos(stage, gt, seed=100 + stage):
            assert store.add_demo(demo)
    return store


@pytest.fixture(scope="module")
def store_template(tmp_path_factory):
    path = tmp_path_factory.mktemp("memory") / "db"
    build_store(path)
    return path


@pytest.fixture
def store(store_template, tmp_path):
    path = tmp_path / "db"
    shutil.copytree(store_template, path)
    return MemoryStore.open(str(path), create=False)


def tiny_config(run_dir, algorithm="er", **train) -> RunConfig:
    cfg = RunConfig(suite="libero_object", tasks=[3, 7], seed=5, run_dir=str(run_dir))
    cfg.policy = PolicyConfig(
        image_embed_dim=8, language_embed_dim=8, proprio_embed_dim=8, input_mlp_hidden=16, history=3,
        n_layers=1, n_heads=2, head_dim=4, mlp_dim=16, gmm_hidden=16, gmm_layers=1, gmm_modes=2,
    )
    settings = dict(algorithm=algorithm, batch_size=8, replay_batch_size=4, n_epochs=3, eval_every=0, num_threads=1)
    cfg.train = TrainConfig(**{**settings, **train})
    cfg.algorithms["packnet"] = PackNetConfig(post_prune_epochs=1)
    cfg.store.n_memory_per_stage = 2
    return cfg


class HeldOutEvaluator:
    """A measurement without the simulator: 'success' on a task = fraction of its frames whose
    mode action is within 0.5 (max-abs) of the demo action.  Records what it was asked."""

    def __init__(self, store: MemoryStore, cfg: RunConfig) -> None:
        frame = store.demos_frame(columns=["demo_id", "stage"])
        self.data = {}
        for stage, task in enumerate(cfg.tasks):
            ids = frame.demo_id[frame.stage == stage].tolist()
            self.data[task] = WindowDataset(store.load_frames(ids), cfg.policy.history)
        self.calls: list[tuple[list[int], dict]] = []

    def __call__(self, policy, tasks, meta=None):
        self.calls.append((list(tasks), dict(meta or {})))
        out = {}
        with torch.no_grad():
            policy.eval()
            for task in tasks:
                ds = self.data[task]
                batch = ds.batch(np.arange(len(ds)))
                pred = policy(batch).last_step().mode()
                out[task] = float(((pred - batch["actions"][:, -1]).abs().max(-1).values < 0.5).float().mean())
            policy.train()
        return out


def state_of(path):
    return load_checkpoint(path)["policy_state"]


def assert_same_weights(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


@pytest.mark.parametrize("algorithm", ["seqft", "er", "agem", "ewc", "packnet", "multitask"])
def test_every_algorithm_runs_two_stages_with_evaluation(store, tmp_path, algorithm):
    cfg = tiny_config(tmp_path / "run", algorithm, eval_every=2)
    evaluator = HeldOutEvaluator(store, cfg)
    result = run_lifelong(cfg, store, evaluator=evaluator, progress=False)
    assert result.stages == [0, 1] and result.stage_tasks == [3, 7]
    n_rows = 1 if algorithm == "multitask" else 2
    assert result.success_matrix.shape == (n_rows, 2) and len(result.checkpoints) == n_rows
    if algorithm != "multitask":
        assert np.isnan(result.success_matrix[0, 1]) and not np.isnan(result.success_matrix[1]).any()
    epochs_per_row = cfg.train.n_epochs
    assert [e["stage"] for e in result.loss_curve] == sorted(list(range(n_rows)) * epochs_per_row)
    assert all(np.isfinite(e["loss"]) for e in result.loss_curve)
    # evaluation every 2 epochs and at the stage's last epoch; PackNet asks one task at a time
    asked = [tasks for tasks, _ in evaluator.calls]
    if algorithm == "packnet":
        assert [3] in asked and [7] in asked and all(len(t) == 1 for t in asked)
    elif algorithm == "multitask":
        assert asked == [[3, 7], [3, 7]]
    else:
        assert asked == [[3], [3], [3, 7], [3, 7]]
    assert evaluator.calls[0][1]["image_encoder_id"] == "synthetic-image"
    # M: two random demos per stage, in the result (the run owns M: the store records none)
    assert len(result.memory_ids) == 4 and set(result.memory_ids) <= set(store.demo_ids())
    assert "in_memory" not in store.demos_frame().columns
    assert json.loads((tmp_path / "run" / "success_matrix.json").read_text())["stage_tasks"] == [3, 7]
    starts = json.loads((tmp_path / "run" / "stage_start_losses.json").read_text())
    assert sorted(starts) == (["0"] if algorithm == "multitask" else ["0", "1"])  # multitask trains once, jointly
    assert all(len(v) > 0 and all(np.isfinite(v)) for v in starts.values())
    assert (tmp_path / "run" / "provenance.json").exists()
    policy, meta = load_policy(result.final_checkpoint, stage=0)
    assert meta["algorithm"] == algorithm and meta["image_encoder_id"] == "synthetic-image"


@pytest.mark.parametrize("algorithm", ["er", "packnet", "multitask"])
def test_stage_checkpoints_give_the_success_matrix_after_training(store, tmp_path, algorithm):
    cfg = tiny_config(tmp_path / "run", algorithm)  # eval_every 0: training measures nothing
    result = run_lifelong(cfg, store, progress=False)
    assert result.success_matrix is None
    evaluator = HeldOutEvaluator(store, cfg)
    rows = evaluate_stage_checkpoints(tmp_path / "run", evaluator)
    # the same numbers as evaluating each stage's saved weights directly
    expected = []
    for position, path in enumerate(result.checkpoints):
        seen = [0, 1] if algorithm == "multitask" else list(range(position + 1))
        row = [None, None]
        for p in seen:
            policy, _ = load_policy(path, stage=p)
            row[p] = HeldOutEvaluator(store, cfg)(policy, [cfg.tasks[p]])[cfg.tasks[p]]
        expected.append(row)
    assert rows == expected
    asked = [tasks for tasks, _ in evaluator.calls]
    assert asked == {"er": [[3], [3, 7]], "packnet": [[3], [3], [7]], "multitask": [[3, 7]]}[algorithm]
    written = json.loads((tmp_path / "run" / "success_matrix.json").read_text())
    assert written["rows"] == expected and written["rows_from"] == "stage checkpoints"
    assert written["stage_tasks"] == [3, 7]


def test_stage_evaluation_refuses_an_untrained_run(tmp_path):
    with pytest.raises(CheckpointError, match="train the run"):
        evaluate_stage_checkpoints(tmp_path / "nothing", lambda *a: {})


class CrashingStore:
    """The real store, except that loading the frames of stage ``crash_stage`` dies (a kill)."""

    def __init__(self, store: MemoryStore, crash_stage: int) -> None:
        self._store, self._crash = store, set(store.demo_ids(stage=crash_stage))

    def load_frames(self, demo_ids):
        if set(demo_ids) & self._crash:
            raise KeyboardInterrupt("simulated kill")
        return self._store.load_frames(demo_ids)

    def __getattr__(self, name):
        return getattr(self._store, name)


@pytest.mark.parametrize("algorithm", ["er", "packnet", "ewc"])
def test_resume_after_a_kill_gives_bit_identical_weights(store_template, tmp_path, algorithm):
    uninterrupted_store = tmp_path / "db1"
    shutil.copytree(store_template, uninterrupted_store)
    full = run_lifelong(tiny_config(tmp_path / "full", algorithm), MemoryStore.open(str(uninterrupted_store)),
                        progress=False)

    crash_store_path = tmp_path / "db2"
    shutil.copytree(store_template, crash_store_path)
    store = MemoryStore.open(str(crash_store_path))
    cfg = tiny_config(tmp_path / "killed", algorithm)
    with pytest.raises(KeyboardInterrupt):
        run_lifelong(cfg, CrashingStore(store, crash_stage=1), progress=False)
    assert (tmp_path / "killed" / "checkpoints" / "stage_00.pt").exists()
    assert not (tmp_path / "killed" / "checkpoints" / "stage_01.pt").exists()
    resumed = run_lifelong(cfg, store, progress=False)
    assert resumed.resumed_from_stage == 1
    assert_same_weights(state_of(full.final_checkpoint), state_of(resumed.final_checkpoint))
    assert resumed.memory_ids == full.memory_ids
    assert resumed.loss_curve == full.loss_curve
    resume_state = load_checkpoint(tmp_path / "killed" / "checkpoints" / "resume.pt")
    assert {"optimizer_state", "rng", "lifelong", "algorithm_state"} <= set(resume_state)


def test_resume_refuses_a_different_config(store, tmp_path):
    run_lifelong(tiny_config(tmp_path / "run"), store, progress=False)
    other = tiny_config(tmp_path / "run")
    other.policy.n_layers = 2
    with pytest.raises(CheckpointError, match=r"different config \(differs in: policy.n_layers\)"):
        run_lifelong(other, store, progress=False)
    fresh = run_lifelong(other, store, progress=False, resume=False)
    assert fresh.resumed_from_stage is None


def test_resume_accepts_other_execution_settings(store, tmp_path):
    run_lifelong(tiny_config(tmp_path / "run"), store, progress=False)
    elsewhere = tiny_config(tmp_path / "run")
    elsewhere.train.num_threads, elsewhere.review.n_workers, elsewhere.encoder.batch_size = 2, 4, 8
    elsewhere.store.retrieval_ram_mb = 0
    resumed = run_lifelong(elsewhere, store, progress=False)
    assert resumed.resumed_from_stage == 2  # nothing left to train, and no refusal


def test_resume_ignores_the_review_section(store, tmp_path):
    """The review settings configure later reviews, not the lifelong run: changed review defaults
    must not lock a finished run out of resuming or of stage evaluation."""
    run_lifelong(tiny_config(tmp_path / "run"), store, progress=False)
    later = tiny_config(tmp_path / "run")
    later.review.k, later.review.low_frac = 4, 0.2
    resumed = run_lifelong(later, store, progress=False)
    assert resumed.resumed_from_stage == 2


def test_resume_reads_a_checkpoint_config_of_the_flat_layout(store, tmp_path):
    """resume.pt files written before the per-algorithm sections kept EWC/PackNet fields in train."""
    cfg = tiny_config(tmp_path / "run")
    run_lifelong(cfg, store, progress=False)
    path = tmp_path / "run" / "checkpoints" / "resume.pt"
    state = torch.load(path, weights_only=True)
    sections = state["config"].pop("algorithms")
    state["config"]["train"].update(ewc_lambda=sections["ewc"]["lambda_"], ewc_gamma=sections["ewc"]["gamma"],
                                    packnet_prune_ratio=sections["packnet"]["prune_ratio"],
                                    packnet_post_prune_epochs=sections["packnet"]["post_prune_epochs"])
    torch.save(state, path)
    assert run_lifelong(tiny_config(tmp_path / "run"), store, progress=False).resumed_from_stage == 2
    other = tiny_config(tmp_path / "run")
    other.algorithms["ewc"].lambda_ = 1.0
    with pytest.raises(CheckpointError, match=r"differs in: algorithms.ewc"):
        run_lifelong(other, store, progress=False)


def test_a_run_recorded_before_render_profiles_resumes_as_full_and_a_lowpoly_config_is_refused(store, tmp_path):
    cfg = tiny_config(tmp_path / "run")
    run_lifelong(cfg, store, progress=False)
    path = tmp_path / "run" / "checkpoints" / "resume.pt"
    state = torch.load(path, weights_only=True)
    del state["config"]["env"]["render_profile"]
    torch.save(state, path)
    assert run_lifelong(tiny_config(tmp_path / "run"), store, progress=False).resumed_from_stage == 2
    other = tiny_config(tmp_path / "run")
    other.env.render_profile = "lowpoly"
    # the store's frames are full-profile: refused before the resume checkpoint is even read
    with pytest.raises(EncoderMismatchError, match=r"render profile 'full'.*'lowpoly-4000'"):
        run_lifelong(other, store, progress=False)


def test_training_never_reads_the_task_labels(store_template, tmp_path):
    scrambled_path = tmp_path / "scrambled"
    build_store(scrambled_path, gt_tasks=("task_b_but_called_z", "task_a_but_called_y"))
    plain_path = tmp_path / "plain"
    shutil.copytree(store_template, plain_path)
    a = run_lifelong(tiny_config(tmp_path / "a"), MemoryStore.open(str(plain_path)), progress=False)
    b = run_lifelong(tiny_config(tmp_path / "b"), MemoryStore.open(str(scrambled_path)), progress=False)
    assert_same_weights(state_of(a.final_checkpoint), state_of(b.final_checkpoint))


def test_train_cli_runs_and_resumes(store, tmp_path, capsys):
    cfg = tiny_config(tmp_path / "cli-run", "er")
    config_path = tmp_path / "cfg.json"
    config_path.write_text(cfg.to_json())
    argv = ["train", "--config", str(config_path), "--store", store.uri, "--run-dir", str(tmp_path / "cli-run"),
            "--algorithm", "agem", "--seed", "9", "--no-progress"]
    assert main(argv) == 0
    captured = capsys.readouterr()
    out = captured.out
    assert "final checkpoint" in out and "stage_01.pt" in out
    # --no-progress: per-epoch log lines on stderr instead of bars, and the handler is removed after.
    assert "pipeline.lifelong.loop: agem stage 2/2 epoch 1/" in captured.err
    import logging

    assert not logging.getLogger("pipeline").handlers
    meta = load_checkpoint(tmp_path / "cli-run" / "checkpoints" / "stage_01.pt")
    assert meta["algorithm"] == "agem" and meta["config"]["seed"] == 9


def test_input_standardisation_is_fitted_on_the_first_stage_and_survives_resume(store_template, tmp_path):
    full_path, killed_path = tmp_path / "db1", tmp_path / "db2"
    shutil.copytree(store_template, full_path)
    shutil.copytree(store_template, killed_path)
    cfg = tiny_config(tmp_path / "full", "er")
    cfg.policy.input_normalization = "standardize"
    full_store = MemoryStore.open(str(full_path))
    full = run_lifelong(cfg, full_store, progress=False)
    first = WindowDataset(full_store.load_frames(sorted(full_store.demo_ids(stage=0))), cfg.policy.history)
    final = state_of(full.final_checkpoint)
    assert torch.allclose(final["proprio_mean"], first.proprio.mean(0))
    assert torch.allclose(final["agentview_std"], first.agentview.std(0).clamp_min(1e-3))

    killed_cfg = tiny_config(tmp_path / "killed", "er")
    killed_cfg.policy.input_normalization = "standardize"
    store = MemoryStore.open(str(killed_path))
    with pytest.raises(KeyboardInterrupt):
        run_lifelong(killed_cfg, CrashingStore(store, crash_stage=1), progress=False)
    resumed = run_lifelong(killed_cfg, store, progress=False)
    assert_same_weights(final, state_of(resumed.final_checkpoint))
