"""Shared pieces of the reliability drills (``tests/reliability``): small real demo files, a warm
ingest worker whose forked children can be killed, store snapshots for bit-level comparison, and
counted result lines.  (A module of its own, not conftest: ``tests/conftest.py`` owns that name.)

Every drill prints one line ``<drill>: key=value ...`` and, when ``RELIABILITY_FIGURES`` names a
file, appends the same figures to it as JSON (``benchmarks/reliability_drills.py`` reads them).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.config import PolicyConfig, RunConfig, TrainConfig
from pipeline.demos.hdf5 import write_demo_file
from pipeline.demos.types import Demo

REPO = Path(__file__).resolve().parents[2]
SUITE = "libero_object"
#: (task name, instruction) of the files the drills ingest: real libero_object tasks.
TASKS = (
    ("pick_up_the_alphabet_soup_and_place_it_in_the_basket", "pick up the alphabet soup and place it in the basket"),
    ("pick_up_the_cream_cheese_and_place_it_in_the_basket", "pick up the cream cheese and place it in the basket"),
    ("pick_up_the_salad_dressing_and_place_it_in_the_basket", "pick up the salad dressing and place it in the basket"),
)
IMAGE_SIZE = 128


def report(drill: str, **figures) -> dict:
    """Print the drill's counted result line (and record it for the benchmark script)."""
    line = f"{drill}: " + " ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in figures.items())
    print(line)
    target = os.environ.get("RELIABILITY_FIGURES")
    if target:
        with open(target, "a") as fh:
            fh.write(json.dumps({"drill": drill, **figures}) + "\n")
    return figures


def synthetic_images(rng: np.random.Generator, n: int, size: int = IMAGE_SIZE) -> np.ndarray:
    """(n, size, size, 3) uint8 scenes: a colour gradient, a moving box and a little noise."""
    yy, xx = np.mgrid[0:size, 0:size]
    base = rng.uniform(0, 255, 3)
    out = np.empty((n, size, size, 3), np.uint8)
    cx, cy = rng.integers(16, size - 16, 2)
    colour = rng.integers(0, 256, 3)
    for t in range(n):
        img = (base[None, None] * 0.5 + np.stack([xx, yy, (xx + yy) // 2], -1) * 0.5)
        x0, y0 = int(cx + 3 * t) % (size - 16), int(cy + 2 * t) % (size - 16)
        img[y0:y0 + 16, x0:x0 + 16] = colour
        img += rng.normal(0, 4, img.shape)
        out[t] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def make_demo(rng: np.random.Generator, n_steps: int, task: int = 0, init: int = 0) -> Demo:
    task_name, language = TASKS[task]
    return Demo(
        agentview_rgb=synthetic_images(rng, n_steps), eye_in_hand_rgb=synthetic_images(rng, n_steps),
        joint_states=rng.normal(size=(n_steps, 7)), gripper_states=rng.uniform(0, 0.04, (n_steps, 2)),
        ee_pos=rng.normal(size=(n_steps, 3)), ee_ori=rng.normal(size=(n_steps, 3)),
        actions=rng.uniform(-1, 1, (n_steps, 7)), states=rng.normal(size=(n_steps, 9)),
        language=language, suite=SUITE, task_name=task_name, init_state_index=init,
    )


def write_demo_files(directory: Path, n_files: int, demos_per_file: int, seed: int = 0,
                     steps: tuple[int, int] = (3, 6)) -> list[Path]:
    """``n_files`` files (one task each) of ``demos_per_file`` short 128x128 demos, via write_demo_file."""
    rng = np.random.default_rng(seed)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for f in range(n_files):
        demos = [make_demo(rng, int(rng.integers(*steps)), task=f % len(TASKS), init=i) for i in range(demos_per_file)]
        paths.append(write_demo_file(directory / f"{TASKS[f % len(TASKS)][0]}_{f}_demo.hdf5", demos))
    return paths


# --------------------------------------------------------------------------------------------
# The warm ingest worker
# --------------------------------------------------------------------------------------------


@dataclass
class ChildExit:
    exit: int | None
    signal: int | None
    error: str | None = None  #: the child's traceback when its ingest raised


class IngestWorker:
    """Drives ``ingest_zygote.py``: spawn forked ingest children, kill them, reap them."""

    def __init__(self) -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("ingest_zygote.py"))],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=REPO, env=env)
        ready = self._read()
        assert ready.get("ready"), ready

    def _read(self) -> dict:
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"ingest worker died (exit {self.proc.poll()})")
        return json.loads(line)

    def _ask(self, request: dict) -> dict:
        self.proc.stdin.write(json.dumps(request) + "\n")
        self.proc.stdin.flush()
        return self._read()

    def spawn(self, uri: str | Path, files: list[Path], *, stage: int = 0, write_batch: int = 8) -> int:
        return int(self._ask({"cmd": "spawn", "uri": str(uri), "files": [str(f) for f in files], "stage": stage,
                              "write_batch": write_batch})["pid"])

    def spawn_train(self, uri: str | Path, cfg) -> int:
        """A forked child running ``run_lifelong(cfg, store at uri)`` (resuming if it can)."""
        return int(self._ask({"cmd": "spawn", "task": "train", "uri": str(uri), "config": cfg.to_dict()})["pid"])

    def reap(self, pid: int, uri: str | Path | None = None) -> ChildExit:
        reply = self._ask({"cmd": "reap", "pid": pid})
        error = Path(f"{uri}.pid{pid}.error") if uri is not None else None
        return ChildExit(reply["exit"], reply["signal"],
                         error.read_text() if error is not None and error.exists() else None)

    def kill(self, pid: int) -> None:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:  # already exited; reap tells
            pass

    def run(self, uri, files, **kwargs) -> tuple[ChildExit, float]:
        """One uninterrupted ingest; (exit, seconds)."""
        start = time.perf_counter()
        exit_ = self.reap(self.spawn(uri, files, **kwargs), uri)
        return exit_, time.perf_counter() - start

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"cmd": "quit"}) + "\n")
                self.proc.stdin.flush()
                self.proc.wait(timeout=30)
            except (BrokenPipeError, subprocess.TimeoutExpired):
                self.proc.kill()


# --------------------------------------------------------------------------------------------
# Store snapshots
# --------------------------------------------------------------------------------------------

#: demos-table columns that differ between two correct ingests of the same data (when, by whom).
VOLATILE_COLUMNS = ("write_id", "ingested_at", "source_file")


def snapshot(store) -> dict:
    """Everything a store holds that must be equal between two correct ingests of the same input:
    the demos table (but when/where-written columns) and every committed frame, as numpy."""
    frame = store.demos_frame([c for c in store.tables.demos().schema.names if c not in VOLATILE_COLUMNS])
    ids = frame["demo_id"].tolist()
    frames = store.load_frames(ids)
    arrays = {name: getattr(frames, name) for name in (
        "demo_id", "frame_index", "demo_length", "agentview", "eye_in_hand", "joint_states", "gripper_states",
        "ee_pos", "ee_ori", "actions")}
    arrays["language"] = np.stack([frames.language[d] for d in ids]) if ids else np.zeros((0, 0))
    return {"demos": frame, "frames": arrays}


def snapshot_differences(a: dict, b: dict) -> list[str]:
    """Human-readable differences between two snapshots ([] = bit-identical)."""
    diffs = []
    da, db = a["demos"], b["demos"]
    if list(da.columns) != list(db.columns) or len(da) != len(db):
        return [f"demos tables differ in shape: {da.shape} vs {db.shape}"]
    for col in da.columns:
        left, right = da[col].tolist(), db[col].tolist()
        same = all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(left, right))
        if not same:
            diffs.append(f"demos column {col!r} differs")
    for name, x in a["frames"].items():
        y = b["frames"][name]
        if x.shape != y.shape or not np.array_equal(x, y):
            diffs.append(f"frames {name!r} differ")
    return diffs


def demo_counts(store) -> tuple[int, int, int]:
    """(demos rows, distinct content hashes, frame rows incl. invisible orphans)."""
    if not store.tables.exist():
        return 0, 0, 0
    hashes = store.tables.demos().search().select(["content_hash"]).limit(None).to_arrow()["content_hash"].to_pylist()
    return len(hashes), len(set(hashes)), store.tables.frames().count_rows()


# --------------------------------------------------------------------------------------------
# Synthetic-embedding stores and a tiny training config (no encoders, seconds to train)
# --------------------------------------------------------------------------------------------

DIM = 16


def synthetic_store(uri: Path, n_stages: int = 2, per_stage: int = 3, seed: int = 0):
    """A real LanceDB store of random embeddings (learnable actions), ``n_stages`` arrival stages."""
    from store.memory import MemoryStore
    from store.types import EncodedDemo

    rng = np.random.default_rng(seed)
    store = MemoryStore.open(uri)
    for stage in range(n_stages):
        demos = []
        for i in range(per_stage):
            t = int(rng.integers(6, 10))
            av = rng.normal(size=(t, DIM)).astype(np.float32)
            joints = rng.normal(size=(t, 7))
            demos.append(EncodedDemo(
                content_hash=hashlib.sha256(f"{seed}/{stage}/{i}".encode()).hexdigest(),
                description=f"task {stage} demo {i}", language_emb=rng.normal(size=384).astype(np.float32),
                agentview_emb=av, eye_in_hand_emb=rng.normal(size=(t, DIM)).astype(np.float32),
                joint_states=joints, gripper_states=rng.uniform(0, 0.04, (t, 2)), ee_pos=rng.normal(size=(t, 3)),
                ee_ori=rng.normal(size=(t, 3)), actions=np.tanh(av[:, :7] + joints), stage=stage,
                source_file=f"synthetic_{stage}.hdf5", source_demo=f"demo_{i}", suite=SUITE,
                gt_task=f"{SUITE}/task_{stage}", image_encoder_id="synthetic-image",
                language_encoder_id="synthetic-language"))
        assert all(store.add_demos(demos))
    return store


def tiny_config(run_dir: Path, algorithm: str = "er", n_epochs: int = 2, seed: int = 5) -> RunConfig:
    cfg = RunConfig(suite=SUITE, tasks=[0, 1], seed=seed, run_dir=str(run_dir))
    cfg.policy = PolicyConfig(image_embed_dim=8, language_embed_dim=8, proprio_embed_dim=8, input_mlp_hidden=16,
                              history=3, n_layers=1, n_heads=2, head_dim=4, mlp_dim=16, gmm_hidden=16,
                              gmm_layers=1, gmm_modes=2)
    cfg.train = TrainConfig(algorithm=algorithm, batch_size=8, replay_batch_size=4, n_epochs=n_epochs, eval_every=0,
                            num_threads=1)
    cfg.store.n_memory_per_stage = 2
    cfg.review.n_workers = 1
    cfg.review.n_review_rollouts = 2
    return cfg
