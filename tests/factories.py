"""Builders shared by the test modules: synthetic demos, encoded demos, tiny policies, embeddings.

Not a test module (pytest collects nothing here); test modules and the scripts they run in a
subprocess import it as ``from tests.factories import ...`` with the repository root on sys.path
(``python -m pytest`` from the root puts it there).  No test module imports another. Every builder
is deterministic in its arguments (seeds included), so the tests that share one see the same data.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import os
import sys
import time
from pathlib import Path
from types import ModuleType

import h5py
import numpy as np
import pytest
import torch

from models.policy import BCTransformerPolicy
from pipeline.core.config import RunConfig
from pipeline.demos.record import Rollout
from pipeline.demos.types import Demo
from pipeline.sim.suites import get_task
from store.schema import LOW_DIM_WIDTHS
from store.types import EncodedDemo

#: The repository root (scripts and benchmarks are found from here).
REPO = Path(__file__).resolve().parents[1]


def load_benchmark(name: str, monkeypatch: pytest.MonkeyPatch | None = None, folder: str = "benchmarks") -> ModuleType:
    """``<folder>/<name>.py`` (a benchmark or script) imported as module ``name``, registered in
    sys.modules (dataclasses resolve their module by name): through ``monkeypatch`` (undone after
    the test) when given."""
    spec = importlib.util.spec_from_file_location(name, REPO / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    if monkeypatch is not None:
        monkeypatch.setitem(sys.modules, spec.name, module)
    else:
        sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


# --------------------------------------------------------------------------------------------
# Demos (pipeline.demos) with real arrays, no sim
# --------------------------------------------------------------------------------------------

SUITE = "libero_object"
TASK_NAME = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
LANGUAGE = "pick up the alphabet soup and place it in the basket"


def make_demo(rng: np.random.Generator, n_steps: int, init: int | None = 0, size: int = 16, state_dim: int = 11,
              task_name: str = TASK_NAME, suite: str = SUITE) -> Demo:
    """A valid demo of random arrays (``size``-pixel images), by default of the soup task."""
    return Demo(
        agentview_rgb=rng.integers(0, 256, (n_steps, size, size, 3), dtype=np.uint8),
        eye_in_hand_rgb=rng.integers(0, 256, (n_steps, size, size, 3), dtype=np.uint8),
        joint_states=rng.normal(size=(n_steps, 7)),
        gripper_states=rng.normal(size=(n_steps, 2)),
        ee_pos=rng.normal(size=(n_steps, 3)),
        ee_ori=rng.normal(size=(n_steps, 3)),
        actions=rng.uniform(-1, 1, size=(n_steps, 7)),
        states=rng.normal(size=(n_steps, state_dim)),
        executed_actions=rng.uniform(-1, 1, size=(n_steps, 7)),
        language=LANGUAGE,
        suite=suite,
        task_name=task_name,
        init_state_index=init,
        expert_seed=1234 + (init or 0),
        dart_noise_std=0.05,
    )


def write_official_libero_file(path: Path, rng: np.random.Generator, n_demos: int, with_ee_split: bool) -> list[dict]:
    """A file built the way LIBERO's scripts/create_dataset.py builds its datasets."""
    bddl = f"/somewhere/libero/libero/bddl_files/libero_object/{TASK_NAME}.bddl"
    episodes = []
    with h5py.File(path, "w") as f:
        grp = f.create_group("data")
        grp.attrs["env_name"] = "Libero_Floor_Manipulation"
        grp.attrs["problem_info"] = json.dumps({"problem_name": "libero_floor_manipulation",
                                                "domain_name": "robosuite",
                                                "language_instruction": "pick the alphabet soup and place it in the basket"})
        grp.attrs["macros_image_convention"] = "opengl"
        grp.attrs["bddl_file_name"] = bddl
        grp.attrs["bddl_file_content"] = "(define (problem LIBERO_Floor_Manipulation))"
        grp.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Floor_Manipulation", "env_kwargs": {}})
        total = 0
        for i in range(n_demos):
            n = int(rng.integers(3, 8))
            ep = {
                "agentview_rgb": rng.integers(0, 256, (n, 12, 12, 3), dtype=np.uint8),
                "eye_in_hand_rgb": rng.integers(0, 256, (n, 12, 12, 3), dtype=np.uint8),
                "joint_states": rng.normal(size=(n, 7)),
                "gripper_states": rng.normal(size=(n, 2)),
                "ee_states": rng.normal(size=(n, 6)),
                "actions": rng.uniform(-1, 1, (n, 7)),
                "states": rng.normal(size=(n, 9)),
            }
            episodes.append(ep)
            g = grp.create_group(f"demo_{i}")
            obs = g.create_group("obs")
            for key in ("gripper_states", "joint_states", "ee_states", "agentview_rgb", "eye_in_hand_rgb"):
                obs.create_dataset(key, data=ep[key])
            if with_ee_split:
                obs.create_dataset("ee_pos", data=ep["ee_states"][:, :3])
                obs.create_dataset("ee_ori", data=ep["ee_states"][:, 3:])
            g.create_dataset("actions", data=ep["actions"])
            g.create_dataset("states", data=ep["states"])
            g.create_dataset("robot_states", data=rng.normal(size=(n, 9)))
            dones = np.zeros(n, dtype=np.uint8)
            dones[-1] = 1
            g.create_dataset("rewards", data=dones)
            g.create_dataset("dones", data=dones)
            g.attrs["num_samples"] = n
            g.attrs["model_file"] = "<mujoco/>"
            g.attrs["init_state"] = ep["states"][0]
            total += n
        grp.attrs["num_demos"] = n_demos
        grp.attrs["total"] = total
    return episodes


class SyntheticRecorder:
    """Records random demos instead of running the sim (the scheduler and the files are real).

    Fails deterministically on init states divisible by 4, and logs every request to a file next
    to the demos so the test can see which init states were ever asked for."""

    def __init__(self, suite: str, task_index: int, cfg: RunConfig) -> None:
        self.task = get_task(suite, task_index)
        self.log = Path(cfg.demos.out_dir) / f"requests_{os.getpid()}.txt"

    def record(self, init: int, seed: int):
        with open(self.log, "a") as handle:
            handle.write(f"{self.task.index} {init}\n")
        time.sleep(float(os.environ.get("SYNTHETIC_RECORD_SECONDS", "0")))  # to be killed midway
        rng = np.random.default_rng(seed)
        n = 3 + init % 5
        rollout = Rollout(states=rng.normal(size=(n, 5)), actions=np.zeros((n, 7)), executed_actions=np.zeros((n, 7)),
                          success=init % 4 != 0, success_step=None if init % 4 == 0 else n - 1, finished=True)
        if not rollout.kept:
            return None, rollout
        demo = make_demo(rng, n, init=init, task_name=self.task.name, suite=self.task.suite)
        demo.language = self.task.language
        return demo, rollout

    def close(self) -> None:
        pass


def generation_cfg(out_dir: Path, n_demos: int, n_workers: int = 1) -> RunConfig:
    """A generation config writing under ``out_dir`` whose train init states are 10..19."""
    cfg = RunConfig()
    cfg.demos.out_dir = str(out_dir)
    cfg.demos.n_demos_per_task = n_demos
    cfg.demos.n_workers = n_workers
    cfg.env.deploy_init_states = list(range(0, 10)) + list(range(20, 50))  # train: 10..19
    return cfg


# --------------------------------------------------------------------------------------------
# Encoded demos (store) with random vectors
# --------------------------------------------------------------------------------------------

#: Widths of make_encoded_demo's agentview, eye-in-hand and language vectors.
DV, DW, DL = 16, 8, 6


def make_encoded_demo(i: int, *, T: int = 5, stage: int = 0, dv: int = DV, dw: int = DW, dl: int = DL,
                      gt_task: str | None = None, n_aug: int = 0, image_encoder_id: str = "img-test",
                      language_encoder_id: str = "lang-test", rng: np.random.Generator | None = None,
                      **overrides) -> EncodedDemo:
    """Demo ``i`` with random vectors seeded by ``i`` (so is its content hash); ``overrides``
    replace fields."""
    rng = rng or np.random.default_rng(1000 + i)
    demo = EncodedDemo(
        content_hash=hashlib.sha256(f"demo {i}".encode()).hexdigest(),
        description=f"please do thing number {i}",
        language_emb=rng.normal(size=dl).astype(np.float32),
        agentview_emb=rng.normal(size=(T, dv)).astype(np.float32),
        eye_in_hand_emb=rng.normal(size=(T, dw)).astype(np.float32),
        **{name: rng.normal(size=(T, w)) for name, w in LOW_DIM_WIDTHS.items()},
        stage=stage,
        source_file="synthetic.hdf5",
        source_demo=f"demo_{i}",
        suite="libero_object",
        gt_task=gt_task or f"libero_object/task_{i % 3}",
        image_encoder_id=image_encoder_id,
        language_encoder_id=language_encoder_id,
        agentview_aug=rng.normal(size=(T, n_aug, dv)).astype(np.float32) if n_aug else None,
        eye_in_hand_aug=rng.normal(size=(T, n_aug, dw)).astype(np.float32) if n_aug else None,
    )
    return dataclasses.replace(demo, **overrides) if overrides else demo


# --------------------------------------------------------------------------------------------
# A tiny run config and policy (pipeline.lifelong rollouts, review)
# --------------------------------------------------------------------------------------------


def tiny_cfg(step_cap: int = 4) -> RunConfig:
    """A run config with a one-layer policy and ``step_cap`` steps per episode."""
    cfg = RunConfig(suite="libero_object")
    cfg.policy.n_layers = 1
    cfg.policy.n_heads = 2
    cfg.policy.head_dim = 16
    cfg.policy.mlp_dim = 32
    cfg.policy.gmm_hidden = 32
    cfg.policy.gmm_layers = 1
    cfg.policy.input_mlp_hidden = 32
    cfg.policy.history = 4
    cfg.encoder.num_threads = 1
    cfg.env.step_caps = {s: step_cap for s in cfg.env.step_caps}
    return cfg


def tiny_policy(cfg: RunConfig, dim: int = 1280, seed: int = 0) -> BCTransformerPolicy:
    """A seeded random policy of ``cfg.policy`` over ``dim``-wide image embeddings, in eval mode."""
    torch.manual_seed(seed)
    return BCTransformerPolicy(cfg.policy, agentview_dim=dim, eye_in_hand_dim=dim).eval()


# --------------------------------------------------------------------------------------------
# Embeddings with a known divergence point (pipeline.review.weighting, reports)
# --------------------------------------------------------------------------------------------

#: The width of straight_demo's embeddings.
EMBED_DIM = 16


def straight_demo(length: int = 120, rng_seed: int = 0) -> np.ndarray:
    """A demo moving at constant speed along the first axis (plus tiny noise)."""
    rng = np.random.default_rng(rng_seed)
    t = np.arange(length, dtype=np.float64)
    emb = np.zeros((length, EMBED_DIM))
    emb[:, 0] = t
    return emb + 1e-3 * rng.standard_normal(emb.shape)


def diverging_rollout(demo: np.ndarray, diverge_at: int, length: int) -> np.ndarray:
    """Follows the demo exactly up to ``diverge_at``, then moves along an orthogonal axis.

    For demo frames t > diverge_at the closest rollout frame is the divergence point, so the EDC is
    ~0 before it and exactly (t - diverge_at) after it.
    """
    follow = demo[: diverge_at + 1].copy()
    n_off = length - len(follow)
    off = np.repeat(demo[diverge_at][None], n_off, axis=0)
    off[:, 1] = np.arange(1, n_off + 1) * 1.0
    return np.concatenate([follow, off]).astype(np.float32)
