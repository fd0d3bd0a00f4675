"""Pure helpers of the flows: content-keyed cache keys, the retry condition, runners, tables."""

from __future__ import annotations

import pytest

from flows.common import artifact_key, content_cache_key, file_digest, is_transient_sim_error, markdown_table
from flows.monitor import below_threshold
from flows.runners import DASK_CLIENT_TIMEOUT_S, make_task_runner
from pipeline.core.errors import CheckpointError, UnknownNameError


def test_cache_key_follows_file_content_not_path(tmp_path):
    path = tmp_path / "policy.pt"
    key = content_cache_key("checkpoint")
    path.write_bytes(b"weights v1")
    k1 = key(None, {"checkpoint": str(path), "task": 0})
    assert key(None, {"checkpoint": str(path), "task": 0}) == k1
    path.write_bytes(b"weights v2")  # same path, new content
    k2 = key(None, {"checkpoint": str(path), "task": 0})
    assert k2 != k1
    assert key(None, {"checkpoint": str(path), "task": 1}) != k2, "other parameters count too"
    copy = tmp_path / "elsewhere.pt"
    copy.write_bytes(b"weights v2")
    assert key(None, {"checkpoint": str(copy), "task": 0}) == k2, "same bytes elsewhere: same key"


def test_directory_digest_sees_every_file(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "x.bin").write_bytes(b"1")
    d1 = file_digest(tmp_path)
    (tmp_path / "a" / "y.bin").write_bytes(b"2")
    assert file_digest(tmp_path) != d1


def test_only_simulator_start_up_failures_are_retried():
    from OpenGL.raw.EGL._errors import EGLError

    assert is_transient_sim_error(EGLError(err=0x3002, baseOperation=None))
    assert is_transient_sim_error(RuntimeError("Default framebuffer is not complete"))
    assert not is_transient_sim_error(CheckpointError("base checkpoint 'x.pt' does not exist"))
    assert not is_transient_sim_error(TypeError("batch() got an unexpected keyword argument 'rng'"))
    assert not is_transient_sim_error(RuntimeError("mat1 and mat2 shapes cannot be multiplied"))


def test_runner_kinds():
    assert make_task_runner("inline") is None
    assert type(make_task_runner("process", max_workers=2)).__name__ == "ProcessPoolTaskRunner"
    dask = make_task_runner("dask", address="tcp://10.0.0.1:8786")
    assert type(dask).__name__ == "DaskTaskRunner" and dask.address == "tcp://10.0.0.1:8786"
    # Both forms give the client distributed's 30 s default x 10: its close waits 2 x this.
    local = make_task_runner("dask", max_workers=2)
    for runner in (dask, local):
        assert runner.client_kwargs["timeout"] == DASK_CLIENT_TIMEOUT_S >= 300
    assert local.cluster_kwargs["n_workers"] == 2 and local.cluster_kwargs["threads_per_worker"] == 1
    with pytest.raises(UnknownNameError, match="'thread'.*process, inline, dask"):
        make_task_runner("thread")


def test_threshold_table_and_keys():
    assert below_threshold({0: 0.2, 3: 0.5, 1: 0.9}, 0.5) == [0]
    assert markdown_table([{"a": 1, "b": 0.12345}]) == "| a | b |\n|---|---|\n| 1 | 0.123 |"
    assert artifact_key("review", "libero_object", "seed1") == "review-libero-object-seed1"
