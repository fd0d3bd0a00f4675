"""Render profiles: mesh simplification (synthetic meshes, milliseconds), the profile ids, the
refusals to mix profiles (demo files, ingest, store, rollouts, episode cache) and one real-sim
check that ``lowpoly`` changes pixels only."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from pipeline.core.config import RunConfig
from pipeline.core.errors import DemoFileError, EncoderMismatchError, ValidationError
from pipeline.core.modes import RenderProfile
from pipeline.demos.hdf5 import read_demo_file, write_demo_file
from pipeline.demos.types import default_meta
from pipeline.demos.outdir import _check_generation, generation_settings
from pipeline.lifelong.checkpoint import save_checkpoint
from pipeline.lifelong.episode import PolicySource, check_encoder_ids, rollout_image_source_id
from pipeline.lifelong.episode_cache import EpisodeCache
from pipeline.lifelong.ingest import encode_demo, ingest_demo_files, render_profile_of_files
from pipeline.lifelong.loop import run_lifelong
from pipeline.lifelong.rollout import RolloutPool, episode_jobs
from pipeline.sim.envs import LiberoEnv
from pipeline.sim.render_profile import (
    LOWPOLY_MAX_FACES,
    embedding_source_id,
    profile_from_id,
    profile_of_generation,
    render_profile_id,
    simplify_triangles,
    split_embedding_source_id,
)
from store.memory import MemoryStore
from tests.factories import SUITE, make_demo, tiny_cfg, tiny_policy

ENCODER = "efficientnet-lite0/imagenet/avgpool/upright/imagenet-norm/128px"


def sphere_soup(n_lat: int = 40, n_lon: int = 80):
    """A UV sphere as MuJoCo stores meshes: a triangle soup (3 own vertices per face), with one
    normal index and one texcoord index per face corner."""
    lat = np.linspace(0, np.pi, n_lat + 1)
    lon = np.linspace(0, 2 * np.pi, n_lon + 1)
    grid = np.stack([np.outer(np.sin(lat), np.cos(lon)), np.outer(np.sin(lat), np.sin(lon)),
                     np.outer(np.cos(lat), np.ones_like(lon))], axis=-1)
    tris = []
    for i in range(n_lat):
        for j in range(n_lon):
            a, b, c, d = grid[i, j], grid[i + 1, j], grid[i + 1, j + 1], grid[i, j + 1]
            if i > 0:
                tris.append((a, b, d))
            if i < n_lat - 1:
                tris.append((b, c, d))
    tris = np.asarray(tris, np.float32)  # (F, 3 corners, 3)
    verts = tris.reshape(-1, 3)
    faces = np.arange(len(verts), dtype=np.int32).reshape(-1, 3)
    corner_ids = np.arange(len(verts), dtype=np.int32).reshape(-1, 3) + 1000  # distinct per corner
    return verts, faces, corner_ids, corner_ids + 5000


def test_simplify_reaches_the_budget_and_keeps_the_shape_and_each_corners_attributes():
    verts, faces, normals, texcoords = sphere_soup()
    assert len(faces) > 5000
    out = simplify_triangles(verts, faces, normals, texcoords, max_faces=800)
    assert out is not None
    assert 400 <= len(out.faces) <= 800
    assert out.faces.min() >= 0 and out.faces.max() < len(out.vertices) <= len(verts)
    # still a unit sphere: the surviving vertices stay near radius 1
    radius = np.linalg.norm(out.vertices[np.unique(out.faces)], axis=1)
    assert np.abs(radius - 1).max() < 0.05
    # every new triangle carries the normal and texcoord indices of one original triangle's corners
    original = {tuple(sorted(r)) for r in normals.tolist()}
    assert all(tuple(sorted(r)) in original for r in out.face_normals.tolist())
    corner_of = dict(zip(normals.ravel().tolist(), texcoords.ravel().tolist()))
    assert [[corner_of[n] for n in row] for row in out.face_normals.tolist()] == out.face_texcoords.tolist()


def test_simplify_is_deterministic_and_leaves_small_meshes_alone():
    verts, faces, normals, texcoords = sphere_soup()
    a = simplify_triangles(verts, faces, normals, None, max_faces=800)
    b = simplify_triangles(verts, faces, normals, None, max_faces=800)
    assert a.face_texcoords is None
    assert np.array_equal(a.faces, b.faces) and np.array_equal(a.vertices, b.vertices)
    assert simplify_triangles(verts, faces, normals, texcoords, max_faces=len(faces)) is None
    with pytest.raises(ValidationError, match="max_faces"):
        simplify_triangles(verts, faces, normals, texcoords, max_faces=3)


def test_profile_ids():
    assert render_profile_id("full") == "full"
    assert render_profile_id(RenderProfile.LOWPOLY) == f"lowpoly-{LOWPOLY_MAX_FACES}"
    # "full" keeps every id made before profiles existed
    assert embedding_source_id(ENCODER, "full") == ENCODER
    low = embedding_source_id(ENCODER, "lowpoly-4000")
    assert low != ENCODER and split_embedding_source_id(low) == (ENCODER, "lowpoly-4000")
    assert split_embedding_source_id(ENCODER) == (ENCODER, "full")
    assert profile_of_generation({}) == "full"
    assert profile_of_generation({"render_profile": "lowpoly-4000"}) == "lowpoly-4000"
    assert all(profile_from_id(render_profile_id(p)) is p for p in RenderProfile)
    with pytest.raises(ValidationError, match="lowpoly-2000"):  # another budget is another profile
        profile_from_id("lowpoly-2000")
    with pytest.raises(ValidationError, match="env.render_profile"):
        RunConfig().env.render_profile = "wireframe"


def test_demo_generation_records_the_profile_and_refuses_to_resume_with_another():
    cfg = RunConfig()
    full = generation_settings(cfg, SUITE)
    assert full["render_profile"] == "full"
    _check_generation("old.hdf5", {k: v for k, v in full.items() if k != "render_profile"}, full)  # legacy file
    cfg.env.render_profile = "lowpoly"
    low = generation_settings(cfg, SUITE)
    with pytest.raises(DemoFileError, match="render_profile"):
        _check_generation("old.hdf5", {k: v for k, v in full.items() if k != "render_profile"}, low)


def _demo_file(tmp_path, name: str, profile: str | None, seed: int = 0):
    rng = np.random.default_rng(seed)
    demos = [make_demo(rng, 4, init=i, size=16) for i in range(2)]
    meta = default_meta(demos)
    if profile is not None:
        meta = dataclasses.replace(meta, generation={"render_profile": profile})
    return write_demo_file(tmp_path / name, demos, meta)


class FakeImageEncoder:
    encoder_id, dim, output_range = ENCODER, 4, None

    def encode(self, images):
        return np.asarray(images, np.float32).reshape(len(images), -1)[:, :4] / 255.0


class FakeLanguageEncoder:
    encoder_id, dim = "lang-test", 3

    def encode(self, texts):
        return np.ones((len(texts), 3), np.float32)


def test_ingest_folds_the_profile_into_the_image_id_and_the_store_refuses_to_mix(tmp_path):
    legacy, low = _demo_file(tmp_path, "a.hdf5", None), _demo_file(tmp_path, "b.hdf5", "lowpoly-4000", seed=1)
    assert render_profile_of_files([legacy]) == "full"
    assert render_profile_of_files([low]) == "lowpoly-4000"
    with pytest.raises(ValidationError, match="different profiles"):
        render_profile_of_files([legacy, low])
    demo = read_demo_file(low)[0]
    encoded = encode_demo(demo, "ab" * 32, FakeImageEncoder(), FakeLanguageEncoder(), stage=0, seed=0,
                          source_file=str(low), render_profile="lowpoly-4000")
    assert encoded.image_encoder_id == embedding_source_id(ENCODER, "lowpoly-4000")
    store = MemoryStore.open(tmp_path / "memory")
    ingest_demo_files([low], store, FakeImageEncoder(), FakeLanguageEncoder(), stage=0, progress=False)
    assert store.image_encoder_id == embedding_source_id(ENCODER, "lowpoly-4000")
    with pytest.raises(EncoderMismatchError, match=r"\+render:lowpoly-4000"):  # full frames into a lowpoly store
        ingest_demo_files([legacy], store, FakeImageEncoder(), FakeLanguageEncoder(), stage=1, progress=False)
    assert store.stats()["demos"] == 2
    # training refuses before any work when the config renders another profile than the store's frames
    cfg = tiny_cfg()
    cfg.run_dir = str(tmp_path / "run")
    with pytest.raises(EncoderMismatchError, match="render profile 'lowpoly-4000'.*env.render_profile"):
        run_lifelong(cfg, store, progress=False)
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_rollouts_refuse_a_checkpoint_of_another_profile_and_say_so():
    cfg = RunConfig()
    full = rollout_image_source_id(ENCODER, cfg)
    assert full == ENCODER
    cfg.env.render_profile = "lowpoly"
    low = rollout_image_source_id(ENCODER, cfg)
    check_encoder_ids(low, low, None, "t")
    with pytest.raises(EncoderMismatchError, match="render profile 'full'.*env.render_profile"):
        check_encoder_ids(low, full, None, "libero_object task 0")
    with pytest.raises(EncoderMismatchError, match="memory store"):
        check_encoder_ids(full, None, low, "libero_object task 0")


def test_episode_cache_keys_of_full_profile_episodes_are_the_keys_from_before_profiles(tmp_path):
    cfg = tiny_cfg()
    path = save_checkpoint(tmp_path / "p.pt", tiny_policy(cfg, dim=5), image_encoder_id=ENCODER, algorithm="er")
    source, lang = PolicySource.from_path(path), np.zeros(384, np.float32)
    cache = EpisodeCache(tmp_path / "cache")
    job = episode_jobs(source, SUITE, 0, [30], lang, cfg)[0]
    legacy = dataclasses.replace(job, cfg={**job.cfg, "env": {k: v for k, v in job.cfg["env"].items()
                                                             if k != "render_profile"}})
    assert cache.key(job) == cache.key(legacy)
    cfg.env.render_profile = "lowpoly"
    assert cache.key(episode_jobs(source, SUITE, 0, [30], lang, cfg)[0]) != cache.key(job)


def test_an_in_process_rollout_pool_runs_on_the_callers_threads_and_workers_on_one():
    previous = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # e.g. a review scenario given its share of 2 cores
        assert RolloutPool(1).num_threads == 1
        torch.set_num_threads(2)
        assert RolloutPool(1).num_threads == 2
        assert RolloutPool(2).num_threads == 1 and RolloutPool(1, num_threads=3).num_threads == 3
    finally:
        torch.set_num_threads(previous)


@pytest.mark.sim
def test_lowpoly_draws_fewer_triangles_changes_pixels_only_and_restores_the_model():
    rng = np.random.default_rng(0)
    actions = np.concatenate([0.3 * rng.standard_normal((6, 6)), -np.ones((6, 1))], axis=1)
    runs = {}
    for profile in ("full", "lowpoly"):
        with LiberoEnv(SUITE, 0, render_profile=profile) as env:
            obs = [env.reset(0)] + [env.step(a) for a in actions]
            m = env.sim.model._model
            runs[profile] = dict(states=env.get_sim_state(), obs=obs, faces=m.mesh_face.copy(),
                                 facenum=m.mesh_facenum.copy(), verts=m.mesh_vert.copy(),
                                 normals=m.mesh_facenormal.copy(), texcoords=m.mesh_facetexcoord.copy(),
                                 lowpoly=env.lowpoly_meshes)
    full, low = runs["full"], runs["lowpoly"]
    assert full["lowpoly"] is None
    assert low["lowpoly"]["meshes"] > 5 and low["lowpoly"]["faces_after"] < low["lowpoly"]["faces_before"] / 3
    # physics and the model's own arrays are untouched
    assert np.array_equal(full["states"], low["states"])
    assert all(np.array_equal(full[k], low[k]) for k in ("faces", "facenum", "verts", "normals", "texcoords"))
    # the same scene, drawn with fewer triangles: close but not identical pixels
    diffs = [np.abs(a.agentview_rgb.astype(int) - b.agentview_rgb.astype(int)).mean()
             for a, b in zip(full["obs"], low["obs"])]
    assert 0 < max(diffs) < 12
