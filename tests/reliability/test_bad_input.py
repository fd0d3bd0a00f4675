"""Drill: bad input of every kind is refused with a clear error (the class of pipeline.core.errors and a
message naming the offending thing) and writes NOTHING: row counts and table versions of the store
(and the files of run / output directories) are the same before and after."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from drills import SUITE, TASKS, demo_counts, make_demo, report, write_demo_files
from pipeline.demos.hdf5 import write_demo_file
from pipeline.core.errors import (CheckpointError, DemoFileError, EncoderMismatchError, LifelongError, StoreError,
                             UnknownNameError, UnknownSuiteError, UnknownTaskError, ValidationError)
from pipeline.lifelong.ingest import ingest_demo_files
from store.memory import MemoryStore
from store.types import EncodedDemo


class Tally:
    """Counts bad inputs tried / refused with the expected error and nothing written."""

    def __init__(self) -> None:
        self.tried: dict[str, int] = {}
        self.refused: dict[str, int] = {}

    def expect(self, kind: str, error: type[Exception], match: str, fn, unchanged) -> Exception:
        """Run ``fn``; it must raise ``error`` whose message contains ``match``; ``unchanged()``
        must be true afterwards (nothing written)."""
        self.tried[kind] = self.tried.get(kind, 0) + 1
        with pytest.raises(error) as info:
            fn()
        assert isinstance(info.value, LifelongError), f"{kind}: {type(info.value).__name__} is not a LifelongError"
        assert match in str(info.value), f"{kind}: error {str(info.value)!r} does not name {match!r}"
        assert unchanged(), f"{kind}: something was written"
        self.refused[kind] = self.refused.get(kind, 0) + 1
        return info.value


def store_state(store: MemoryStore) -> tuple:
    """Row counts and table versions: any write changes at least the versions."""
    if not store.tables.exist():
        return (0, 0, 0, None, None)
    return (*demo_counts(store), store.tables.demos().version, store.tables.frames().version)


class IdOnlyEncoder:
    """Stands for a real encoder (its id and width, read from the store the real encoders filled)
    and fails the drill if anything is encoded: every bad input must be refused before encoding."""

    def __init__(self, encoder_id: str, dim: int) -> None:
        self.encoder_id, self.dim, self.calls = encoder_id, dim, 0

    def encode(self, x):
        self.calls += 1
        raise AssertionError(f"{self.encoder_id}: bad input reached the encoder")


class WrongWidthEncoder(IdOnlyEncoder):
    """A mislabelled encoder: claims the table's id and width, returns ``width``-d vectors."""

    def __init__(self, encoder_id: str, dim: int, width: int) -> None:
        super().__init__(encoder_id, dim)
        self.width = width

    def encode(self, x):
        self.calls += 1
        return np.ones((len(x), self.width), np.float32)


def edited_copy(src: Path, dst: Path, edit) -> Path:
    shutil.copy(src, dst)
    with h5py.File(dst, "a") as f:
        edit(f["data"])
    return dst


def replace_dataset(group, name: str, fn) -> None:
    value = group[name][()]
    del group[name]
    group.create_dataset(name, data=fn(value))


def bad_input_drill(tmp_path, worker, *, n_truncations: int, seed: int) -> dict:
    start = time.perf_counter()
    tally = Tally()
    rng = np.random.default_rng(seed)
    good_files = write_demo_files(tmp_path / "good", 1, 2, seed=seed)
    exit_, _ = worker.run(tmp_path / "memory", good_files)  # the real encoders fill the store
    assert exit_.exit == 0, exit_.error
    store = MemoryStore.open(tmp_path / "memory", create=False)
    dims = store.dims()
    image_encoder = IdOnlyEncoder(store.image_encoder_id, dims["agentview"])
    language_encoder = IdOnlyEncoder(store.language_encoder_id, dims["language"])
    before = store_state(store)

    def unchanged() -> bool:
        return store_state(MemoryStore.open(tmp_path / "memory", create=False)) == before

    def ingest(paths, image=image_encoder, language=language_encoder):
        return lambda: ingest_demo_files(paths, store, image, language, stage=1, progress=False)

    # A file of 10 demos (more than one write batch) whose LAST demo is bad: nothing of the file
    # may be written, not even the valid demos before it.
    demos = [make_demo(rng, 3, task=1, init=i) for i in range(10)]
    src = write_demo_file(tmp_path / f"{TASKS[1][0]}_demo.hdf5", demos)
    last = "demo_9"

    def poison(name: str, value: float):
        def edit(data):
            replace_dataset(data[last], name, lambda a: np.where(np.arange(a.size).reshape(a.shape) == 5, value, a))
        return edit

    for name in ("actions", "states", "obs/joint_states", "obs/gripper_states"):
        for value, label in ((np.nan, "nan"), (np.inf, "inf"), (-np.inf, "-inf")):
            path = edited_copy(src, tmp_path / f"{label}_{name.replace('/', '_')}.hdf5", poison(name, value))
            tally.expect(f"NaN/inf in {name}", DemoFileError, last, ingest([path]), unchanged)
    for key in ("obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/joint_states", "obs/gripper_states", "actions",
                "states"):
        path = edited_copy(src, tmp_path / f"missing_{key.replace('/', '_')}.hdf5",
                           lambda data, key=key: data[last].__delitem__(key))
        tally.expect("missing observation key", DemoFileError, f"missing key '{key}'", ingest([path]), unchanged)
    path = edited_copy(src, tmp_path / "short_actions.hdf5",
                       lambda data: replace_dataset(data[last], "actions", lambda a: a[:-1]))
    tally.expect("mismatched lengths", DemoFileError, last, ingest([path]), unchanged)

    # Truncated files: random byte offsets over the whole file.
    size = src.stat().st_size
    for offset in sorted(rng.choice(size, size=n_truncations, replace=False)):
        cut = tmp_path / f"cut_{offset}.hdf5"
        shutil.copy(src, cut)
        os.truncate(cut, int(offset))
        tally.expect("truncated HDF5", DemoFileError, cut.name, ingest([good_files[0], cut]), unchanged)
        cut.unlink()

    # Embedding widths: an encoder giving other widths than the table's; EncodedDemos of wrong widths.
    tally.expect("wrong embedding dims (encoder)", ValidationError, "agentview_emb",
                 ingest([src], image=WrongWidthEncoder(image_encoder.encoder_id, image_encoder.dim, 640),
                        language=WrongWidthEncoder(language_encoder.encoder_id, language_encoder.dim,
                                                   language_encoder.dim)), unchanged)
    template = store.load_frames(store.demo_ids()[:1])
    row = store.demos_frame().iloc[0]

    def encoded(av_dim=1280, eih_dim=1280, lang_dim=384, **changes) -> EncodedDemo:
        t = len(template)
        fields = dict(
            content_hash="ab" * 32, description="put it somewhere", language_emb=np.zeros(lang_dim, np.float32),
            agentview_emb=np.zeros((t, av_dim), np.float32), eye_in_hand_emb=np.zeros((t, eih_dim), np.float32),
            joint_states=template.joint_states, gripper_states=template.gripper_states, ee_pos=template.ee_pos,
            ee_ori=template.ee_ori, actions=template.actions, stage=1, source_file="x.hdf5", source_demo="demo_0",
            suite=SUITE, gt_task=row["suite"] + "/t", image_encoder_id=row["image_encoder_id"],
            language_encoder_id=row["language_encoder_id"])
        return EncodedDemo(**{**fields, **changes})

    for dims in ((1279, 1280, 384), (1280, 512, 384), (1280, 1280, 768), (2048, 2048, 384)):
        tally.expect("wrong embedding dims (EncodedDemo)", ValidationError, "has shape",
                     lambda dims=dims: store.add_demos([encoded(), encoded(*dims, content_hash="cd" * 32)]), unchanged)
    nan_actions = template.actions.copy()
    nan_actions[0, 0] = np.nan
    tally.expect("NaN/inf in actions (EncodedDemo)", ValidationError, "actions",
                 lambda: store.add_demo(encoded(actions=nan_actions)), unchanged)

    # Encoder ids that do not match the table: refused before any encoding.
    for which in ("image", "language"):
        real = image_encoder if which == "image" else language_encoder
        posing = IdOnlyEncoder(f"other-{which}-encoder/v2", real.dim)
        encs = (posing, language_encoder) if which == "image" else (image_encoder, posing)
        tally.expect("encoder id mismatch", EncoderMismatchError, f"other-{which}-encoder/v2",
                     ingest([src], *encs), unchanged)
    assert image_encoder.calls == language_encoder.calls == 0  # nothing bad was ever encoded
    tally.expect("encoder id mismatch", EncoderMismatchError, "r3m",
                 lambda: store.add_demo(encoded(image_encoder_id="r3m-resnet18/abc")), unchanged)

    figures = report("bad-input", tried=sum(tally.tried.values()), refused=sum(tally.refused.values()),
                     truncation_offsets=tally.tried.get("truncated HDF5", 0), kinds=len(tally.tried),
                     seconds=time.perf_counter() - start)
    for kind in tally.tried:
        print(f"  {kind}: tried={tally.tried[kind]} refused={tally.refused.get(kind, 0)}")
    return figures


def test_bad_input_is_refused_and_writes_nothing(tmp_path, ingest_worker):
    bad_input_drill(tmp_path, ingest_worker, n_truncations=10, seed=7)


@pytest.mark.slow
def test_bad_input_full(tmp_path, ingest_worker):
    figures = bad_input_drill(tmp_path, ingest_worker, n_truncations=60, seed=8)
    assert figures["truncation_offsets"] >= 50
