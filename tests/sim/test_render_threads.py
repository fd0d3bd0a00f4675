"""The CPU renderer's thread count (``EnvConfig.render_threads`` -> Mesa's ``LP_NUM_THREADS``): the
per-process bookkeeping (milliseconds) and one real-sim check, in fresh processes, that the count
changes no pixel of an episode."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import numpy as np

from pipeline.core.config import EnvConfig, RunConfig, check_render_threads, fill_fields_added_later
from pipeline.core.errors import ValidationError
from pipeline.lifelong.checkpoint import save_checkpoint
from pipeline.lifelong.episode import PolicySource
from pipeline.lifelong.episode_cache import EpisodeCache
from pipeline.lifelong.loop import EXECUTION_FIELDS
from pipeline.lifelong.rollout import episode_jobs
from pipeline.sim import render_threads
from pipeline.sim.render_threads import LP_NUM_THREADS, apply_render_threads, render_threads_in_effect
from tests.factories import SUITE, tiny_cfg, tiny_policy

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def fresh_process(monkeypatch):
    """As if this process had not opened a camera env yet, with LP_NUM_THREADS unset."""
    monkeypatch.setattr(render_threads, "_in_effect", render_threads._NOT_YET)
    monkeypatch.setenv(LP_NUM_THREADS, "")  # records the variable's state, so the test's writes are undone
    monkeypatch.delenv(LP_NUM_THREADS)


@pytest.mark.parametrize("bad", [-1, 1.5, "2", True])
def test_render_threads_must_be_none_or_a_non_negative_int(bad):
    with pytest.raises(ValidationError, match="env.render_threads"):
        check_render_threads(bad)
    with pytest.raises(ValidationError, match="env.render_threads"):
        EnvConfig(render_threads=bad)


def test_render_threads_default_keeps_mesa_and_round_trips_through_the_run_config():
    cfg = RunConfig()
    assert cfg.env.render_threads is None
    cfg.env.render_threads = 0
    assert RunConfig.from_dict(cfg.to_dict()).env.render_threads == 0
    # a config written before the field existed loads with the default
    data = RunConfig().to_dict()
    del data["env"]["render_threads"]
    assert RunConfig.from_dict(data).env.render_threads is None


def test_a_config_written_before_the_field_resumes_as_one_with_it():
    """A resume compares the saved config with the run's: the old one lacks the field, and the
    thread count is how a run executes, not what it computes."""
    old = RunConfig().to_dict()
    del old["env"]["render_threads"]
    assert fill_fields_added_later(old) == RunConfig().to_dict()
    assert ("env", "render_threads") in EXECUTION_FIELDS


def test_the_thread_count_is_not_part_of_an_episodes_cache_key(tmp_path):
    """The same pixels under any count, so the same episode: keys with 0, None and without the
    field (episodes cached before it existed) are one key."""
    cfg = tiny_cfg()
    path = save_checkpoint(tmp_path / "p.pt", tiny_policy(cfg, dim=5), image_encoder_id="enc", algorithm="er")
    source, lang = PolicySource.from_path(path), np.zeros(384, np.float32)
    cache = EpisodeCache(tmp_path / "cache")
    keys = set()
    for threads in (None, 0, 3):
        cfg.env.render_threads = threads
        keys.add(cache.key(episode_jobs(source, SUITE, 0, [30], lang, cfg)[0]))
    job = episode_jobs(source, SUITE, 0, [30], lang, cfg)[0]
    legacy = dataclasses.replace(job, cfg={**job.cfg, "env": {k: v for k, v in job.cfg["env"].items()
                                                             if k != "render_threads"}})
    keys.add(cache.key(legacy))
    assert len(keys) == 1
    cfg.env.settle_steps += 1  # a field that does decide the episode still changes the key
    assert cache.key(episode_jobs(source, SUITE, 0, [30], lang, cfg)[0]) not in keys


def test_the_first_camera_env_sets_lp_num_threads_and_later_ones_must_agree(fresh_process):
    apply_render_threads(0)
    assert os.environ[LP_NUM_THREADS] == "0"
    assert render_threads_in_effect() == "0"
    apply_render_threads(0)  # the same count again: fine
    apply_render_threads(None)  # "keep what is there": fine
    os.environ[LP_NUM_THREADS] = "3"  # changing the variable afterwards changes nothing Mesa uses
    assert render_threads_in_effect() == "0"
    with pytest.raises(ValidationError, match="new process"):
        apply_render_threads(2)


def test_none_keeps_the_environment_and_is_remembered(fresh_process):
    os.environ[LP_NUM_THREADS] = "2"
    apply_render_threads(None)
    assert os.environ[LP_NUM_THREADS] == "2" and render_threads_in_effect() == "2"
    apply_render_threads(2)
    with pytest.raises(ValidationError, match="LP_NUM_THREADS 2"):
        apply_render_threads(0)


def test_unset_mesa_default_is_named_in_the_refusal(fresh_process):
    apply_render_threads(None)
    assert render_threads_in_effect() is None
    with pytest.raises(ValidationError, match="unset"):
        apply_render_threads(0)


_EPISODE_PIXELS = """
import glob, hashlib, json, os, sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from pipeline.sim.envs import LiberoEnv
from pipeline.sim.render_threads import render_threads_in_effect
threads = None if sys.argv[2] == "default" else int(sys.argv[2])
digests = []
with LiberoEnv("libero_object", 0, render_profile=sys.argv[3], render_threads=threads) as env:
    for init in (0, 7):
        obs = env.reset(init)
        rng = np.random.default_rng(init)
        for _ in range(12):
            h = hashlib.sha1(obs.agentview_rgb.tobytes()); h.update(obs.eye_in_hand_rgb.tobytes())
            digests.append(h.hexdigest())
            obs = env.step(np.concatenate([0.3 * rng.standard_normal(6), [1.0 if len(digests) > 6 else -1.0]]))
    comms = [open(f).read().strip() for f in glob.glob(f"/proc/{os.getpid()}/task/*/comm")]
llvmpipe = sum(name.startswith("llvmpipe") for name in comms)  # Mesa names its rasterizer threads so
print(json.dumps({"in_effect": render_threads_in_effect(), "llvmpipe_threads": llvmpipe, "digests": digests}))
"""


def _episode_pixels(threads: str, profile: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != LP_NUM_THREADS}
    out = subprocess.run([sys.executable, "-c", _EPISODE_PIXELS, str(ROOT), threads, profile], env=env,
                         capture_output=True, text=True, timeout=600, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.parametrize("profile", ["full", "lowpoly"])
def test_the_renderer_thread_count_changes_no_pixel(profile):
    """Two fresh processes, one drawing on the calling thread and one with Mesa's default threads:
    the same 24 frames of both cameras, byte for byte.  The process asked for 0 really has no
    rasterizer threads, so setting the variable inside the process reached Mesa."""
    on_caller = _episode_pixels("0", profile)
    mesa_default = _episode_pixels("default", profile)
    if mesa_default["llvmpipe_threads"] == 0:
        pytest.skip("the GL renderer here is not Mesa llvmpipe (no rasterizer threads to compare)")
    assert on_caller["in_effect"] == "0" and mesa_default["in_effect"] is None
    assert on_caller["llvmpipe_threads"] == 0
    assert len(on_caller["digests"]) == 24
    assert len(set(on_caller["digests"])) > 12  # the frames move
    assert on_caller["digests"] == mesa_default["digests"]
