"""Ingestion with the real encoders (EfficientNet-Lite0, MiniLM) from real HDF5 demo files
(ours, written by pipeline.demos.hdf5, and official-LIBERO-layout files) into a real LanceDB."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pipeline.demos.hdf5 import read_demo_file, write_demo_file
from pipeline.core.errors import DemoFileError, EncoderMismatchError, IngestError, ValidationError
from pipeline.lifelong.ingest import arrival_stream, demo_content_hash, ingest_demo_files, ingest_files_as_stages
from store.memory import MemoryStore
from tests.factories import SUITE, TASK_NAME, make_demo, write_official_libero_file

OTHER_TASK = "pick_up_the_cream_cheese_and_place_it_in_the_basket"
OTHER_LANGUAGE = "pick up the cream cheese and place it in the basket"


@pytest.fixture(scope="module")
def encoders():
    from models.encoders import get_image_encoder, get_language_encoder

    return (get_image_encoder("efficientnet-lite0", num_threads=1, batch_size=32),
            get_language_encoder(num_threads=1))


class CountingEncoder:
    """Wraps a real encoder, counting calls (and optionally posing as another encoder)."""

    def __init__(self, inner, encoder_id: str | None = None, corrupt_call: int | None = None):
        self.inner, self.calls = inner, 0
        self.encoder_id = encoder_id or inner.encoder_id
        self.dim = inner.dim
        self.corrupt_call = corrupt_call

    def encode(self, x):
        self.calls += 1
        out = self.inner.encode(x)
        if self.corrupt_call is not None and self.calls == self.corrupt_call:
            out = out.copy()
            out[0, 0] = np.nan
        return out


def _files(tmp_path):
    rng = np.random.default_rng(0)
    soup = [make_demo(rng, 4 + i, init=i, size=32) for i in range(3)]
    cheese = [dataclasses.replace(make_demo(rng, 3 + i, init=i, size=32, task_name=OTHER_TASK),
                                  language=OTHER_LANGUAGE) for i in range(3)]
    return (write_demo_file(tmp_path / f"{TASK_NAME}_demo.hdf5", soup),
            write_demo_file(tmp_path / f"{OTHER_TASK}_demo.hdf5", cheese))


def test_ingest_our_files_with_real_encoders(tmp_path, encoders):
    image_encoder, language_encoder = encoders
    soup_file, cheese_file = _files(tmp_path)
    store = MemoryStore.open(tmp_path / "memory")
    r0 = ingest_demo_files([soup_file], store, image_encoder, language_encoder, stage=0, seed=0, progress=False)
    r1 = ingest_demo_files([cheese_file], store, image_encoder, language_encoder, stage=1, seed=0, progress=False)
    assert (r0.demos_added, r0.frames_added, r1.demos_added, r1.frames_added) == (3, 15, 3, 12)
    stats = store.stats()
    assert stats["demos"] == 6 and stats["frames"] == 27 and stats["demos_per_stage"] == {0: 3, 1: 3}
    assert stats["image_encoder_id"] == image_encoder.encoder_id
    assert stats["language_encoder_id"] == language_encoder.encoder_id
    assert stats["dims"] == {"agentview": 1280, "eye_in_hand": 1280, "language": 384}

    table = store.demos_frame(["demo_id", "description", "language_emb", "scene_key", "gt_task", "stage",
                               "source_demo", "length"])
    instructions = {read_demo_file(soup_file)[0].language, OTHER_LANGUAGE}
    assert not set(table["description"]) & instructions  # never the original instruction
    assert table["description"].nunique() >= 4  # each demo its own paraphrase
    assert set(table["gt_task"]) == {f"{SUITE}/{TASK_NAME}", f"{SUITE}/{OTHER_TASK}"}
    # Stored vectors are the encoders' outputs.
    demo = read_demo_file(soup_file)[1]
    demo_id = f"demo-{demo_content_hash(demo)[:16]}"
    row = table[table["demo_id"] == demo_id].iloc[0]
    np.testing.assert_allclose(row["language_emb"], language_encoder.encode([row["description"]])[0], atol=1e-5)
    frames = store.load_frames([demo_id])
    np.testing.assert_allclose(frames.agentview, image_encoder.encode(demo.agentview_rgb), atol=1e-4)
    np.testing.assert_allclose(frames.eye_in_hand, image_encoder.encode(demo.eye_in_hand_rgb), atol=1e-4)
    np.testing.assert_allclose(row["scene_key"], frames.agentview[0], atol=0)
    np.testing.assert_array_equal(frames.actions, demo.actions.astype(np.float32))
    # The training stream is a shuffle of the stage.
    stream = arrival_stream(store, 0, seed=1)
    assert sorted(stream) == store.demo_ids(stage=0)
    # Descriptions are fixed by (seed, content): another store, same seed -> same text.
    again = MemoryStore.open(tmp_path / "again")
    ingest_demo_files([soup_file], again, image_encoder, language_encoder, stage=0, seed=0, progress=False)
    assert (again.demos_frame(["demo_id", "description"]).values.tolist()
            == table[table["stage"] == 0][["demo_id", "description"]].values.tolist())


def test_reingest_is_idempotent_and_encodes_nothing(tmp_path, encoders):
    soup_file, _ = _files(tmp_path)
    store = MemoryStore.open(tmp_path / "memory")
    ingest_demo_files([soup_file], store, *encoders, stage=0, progress=False)
    counting = CountingEncoder(encoders[0])
    report = ingest_demo_files([soup_file, soup_file], store, counting, encoders[1], stage=0, progress=False)
    assert (report.demos_added, report.demos_skipped, counting.calls) == (0, 6, 0)
    assert store.stats()["demos"] == 3 and store.stats()["frame_rows"] == 15


def test_encoder_mismatch_writes_nothing(tmp_path, encoders):
    soup_file, cheese_file = _files(tmp_path)
    store = MemoryStore.open(tmp_path / "memory")
    ingest_demo_files([soup_file], store, *encoders, stage=0, progress=False)
    other = CountingEncoder(encoders[0], encoder_id="r3m-resnet18/some-checkpoint")
    with pytest.raises(EncoderMismatchError, match="r3m-resnet18"):
        ingest_demo_files([cheese_file], store, other, encoders[1], stage=1, progress=False)
    assert other.calls == 0  # refused before any encoding
    assert store.stats()["demos"] == 3 and store.stats()["frame_rows"] == 15


def test_invalid_embeddings_write_nothing(tmp_path, encoders):
    soup_file, _ = _files(tmp_path)
    store = MemoryStore.open(tmp_path / "memory")
    corrupt = CountingEncoder(encoders[0], corrupt_call=3)  # the second demo's agentview
    with pytest.raises(ValidationError, match="NaN"):
        ingest_demo_files([soup_file], store, corrupt, encoders[1], stage=0, progress=False)
    assert store.stats()["demos"] == 0


def test_ingest_official_libero_file(tmp_path, encoders):
    path = tmp_path / f"{TASK_NAME}_demo.hdf5"
    episodes = write_official_libero_file(path, np.random.default_rng(3), n_demos=3, with_ee_split=False)
    store = MemoryStore.open(tmp_path / "memory")
    report = ingest_demo_files([path], store, *encoders, stage=0, progress=False)
    assert report.demos_added == 3 and report.frames_added == sum(len(e["actions"]) for e in episodes)
    frames = store.load_frames(store.demo_ids())
    assert frames.agentview.shape == (report.frames_added, 1280)
    assert set(store.demos_frame(["gt_task"])["gt_task"]) == {f"{SUITE}/{TASK_NAME}"}


def test_augmented_variants(tmp_path, encoders):
    """n_aug > 0: each frame also gets embeddings of pipeline.demos.augment's translated/jittered images."""
    soup_file, _ = _files(tmp_path)
    store = MemoryStore.open(tmp_path / "memory", n_aug=2)
    ingest_demo_files([soup_file], store, *encoders, stage=0, progress=False)
    frames = store.load_frames(store.demo_ids())
    assert frames.agentview_aug.shape == (15, 2, 1280) and frames.eye_in_hand_aug.shape == (15, 2, 1280)
    assert not np.allclose(frames.agentview_aug[:, 0], frames.agentview)
    assert not np.allclose(frames.agentview_aug[:, 0], frames.agentview_aug[:, 1])


def test_content_hash():
    rng = np.random.default_rng(0)
    demo = make_demo(rng, 4)
    h = demo_content_hash(demo)
    assert h == demo_content_hash(dataclasses.replace(demo)) and len(h) == 64
    assert demo_content_hash(dataclasses.replace(demo, language="something else")) != h
    actions = demo.actions.copy()
    actions[2, 3] += 1e-9
    assert demo_content_hash(dataclasses.replace(demo, actions=actions)) != h
    images = demo.agentview_rgb.copy()
    images[0, 0, 0, 0] ^= 1
    assert demo_content_hash(dataclasses.replace(demo, agentview_rgb=images)) != h


def _run_config(tmp_path):
    from pipeline.protocols import get_protocol

    cfg = get_protocol("smoke", SUITE)
    cfg.store.uri = str(tmp_path / "memory")
    return cfg


def test_a_bad_file_anywhere_in_a_multi_file_ingest_writes_nothing_and_creates_no_store(tmp_path, encoders,
                                                                                         monkeypatch):
    soup_file, cheese_file = _files(tmp_path)
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"not an hdf5 file")
    cfg = _run_config(tmp_path)
    run = dict(progress=False, image_encoder=encoders[0], language_encoder=encoders[1])
    with pytest.raises(DemoFileError, match="bad.hdf5"):
        ingest_files_as_stages([soup_file, bad], [0, 1], cfg, **run)
    assert not (tmp_path / "memory").exists()
    import pipeline.lifelong.ingest

    reads: list[str] = []
    real_iter = pipeline.lifelong.ingest._iter_demos
    monkeypatch.setattr(pipeline.lifelong.ingest, "_iter_demos", lambda path: (reads.append(path), real_iter(path))[1])
    reports = ingest_files_as_stages([soup_file, cheese_file], [0, 1], cfg, **run)
    assert [(r.stage, r.demos_added) for r in reports] == [(0, 3), (1, 3)]
    assert sorted(reads) == sorted([str(soup_file), str(cheese_file)] * 2)  # read to validate, then to encode
    monkeypatch.undo()
    with pytest.raises(DemoFileError, match="bad.hdf5"):
        ingest_files_as_stages([cheese_file, bad], [2, 3], cfg, **run)
    assert MemoryStore.open(cfg.store.uri, create=False).stats()["demos_per_stage"] == {0: 3, 1: 3}


def test_a_failure_after_validation_says_what_was_committed(tmp_path, encoders):
    soup_file, cheese_file = _files(tmp_path)
    cfg = _run_config(tmp_path)
    # Calls 1-6 encode the soup file's 3 demos (two cameras each); call 9 is the second cheese demo.
    corrupt = CountingEncoder(encoders[0], corrupt_call=9)
    with pytest.raises(IngestError, match=r"cheese.*stage 1.*NaN.*Committed before it: .*soup.*stage 0\): 3 demos added"):
        ingest_files_as_stages([soup_file, cheese_file], [0, 1], cfg, progress=False,
                               image_encoder=corrupt, language_encoder=encoders[1])
    assert MemoryStore.open(cfg.store.uri, create=False).stats()["demos_per_stage"] == {0: 3}
    # A store created by a call that commits nothing is removed again.
    cfg.store.uri = str(tmp_path / "fresh")
    with pytest.raises(IngestError, match="No earlier file was committed"):
        ingest_files_as_stages([soup_file], [0], cfg, progress=False,
                               image_encoder=CountingEncoder(encoders[0], corrupt_call=1),
                               language_encoder=encoders[1])
    assert not (tmp_path / "fresh").exists()


def test_ingest_cli_refuses_a_bad_file_in_one_line_without_creating_the_store(tmp_path, capsys):
    from pipeline.cli.app import main

    soup_file, _ = _files(tmp_path)
    bad = tmp_path / "bad.hdf5"
    bad.write_bytes(b"")
    status = main(["ingest", str(soup_file), str(bad), "--store", str(tmp_path / "memory"), "--suite", SUITE,
                   "--protocol", "smoke"])
    err = capsys.readouterr().err.strip()
    assert status == 1 and "bad.hdf5" in err and err.count("\n") == 0
    assert not (tmp_path / "memory").exists()
