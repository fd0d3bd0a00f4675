"""Ingestion: demo HDF5 files -> frozen encoders -> the LanceDB memory (``store.memory``).

Per demo: the content hash (of its arrays and instruction) decides whether it is already stored
(then it is skipped before any encoding); otherwise both cameras are encoded in batches, the demo
gets its own paraphrased description (``pipeline.language.paraphrase.demo_description``, fixed by the
description seed and the content hash), the description is embedded, and the demo is written
atomically.  The original instruction is never stored as a description; the task's name is kept
only as the metrics-only ``gt_task`` label.

``arrival_stream`` is the order in which a stage's demos are handed to training: shuffled within
the stage by a seed, so that nothing downstream can rely on task order inside a stage.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from models.encoders import get_image_encoder, get_language_encoder
from pipeline.core.config import RunConfig
from pipeline.core.errors import EncoderMismatchError, IngestError, ValidationError, one_line
from pipeline.demos.augment import augment_images
from pipeline.demos.hdf5 import iter_demo_file, read_demo_file_meta
from pipeline.language.paraphrase import demo_description, get_paraphraser
from pipeline.sim.render_profile import embedding_source_id, profile_of_generation
from store.memory import MemoryStore
from store.search import gt_task_label
from store.types import EncodedDemo, demo_id_from_hash

#: An image augmentation: uint8 (N, H, W, 3) images and an rng -> augmented uint8 images.
Augmenter = Callable[[np.ndarray, np.random.Generator], np.ndarray]

#: Arrays of a demo that define its content (with its instruction), in hashing order.
CONTENT_FIELDS: tuple[str, ...] = (
    "agentview_rgb", "eye_in_hand_rgb", "joint_states", "gripper_states", "ee_pos", "ee_ori",
    "actions", "states",
)


def demo_content_hash(demo: Any) -> str:
    """sha256 over the demo's arrays (name, dtype, shape, bytes) and its instruction."""
    digest = hashlib.sha256()
    for name in CONTENT_FIELDS:
        value = getattr(demo, name, None)
        if value is None:
            raise ValidationError(f"demo {getattr(demo, 'key', '?')}: field {name!r} is missing")
        arr = np.ascontiguousarray(value)
        digest.update(f"{name}|{arr.dtype.str}|{arr.shape}|".encode())
        digest.update(arr.tobytes())
    digest.update(b"language|" + str(demo.language).encode("utf-8"))
    return digest.hexdigest()


def _stable_seed(*parts: object) -> int:
    return int.from_bytes(hashlib.sha256("|".join(map(str, parts)).encode()).digest()[:8], "little")


def default_augmenter() -> Augmenter:
    """``pipeline.demos.augment.augment_images``: translation + colour jitter, as the paper trains."""
    return augment_images


def encode_demo(
    demo: Any,
    content_hash: str,
    image_encoder: Any,
    language_encoder: Any,
    *,
    stage: int,
    seed: int,
    source_file: str,
    paraphraser: Any = "template",
    n_aug: int = 0,
    augmenter: Augmenter | None = None,
    render_profile: str = "full",
) -> EncodedDemo:
    """One demo's embeddings and description, ready for ``MemoryStore.add_demo``.

    ``render_profile``: the id of the profile the demo's frames were drawn with (its file's
    generation settings), folded into the stored image-embedding id (``embedding_source_id``).
    """
    description = demo_description(demo.language, content_hash, seed, paraphraser)
    agentview = image_encoder.encode(demo.agentview_rgb)
    eye_in_hand = image_encoder.encode(demo.eye_in_hand_rgb)
    language_emb = language_encoder.encode([description])[0]
    aug_av = aug_eih = None
    if n_aug > 0:
        augment = augmenter or default_augmenter()
        rng = np.random.default_rng(_stable_seed("augment", seed, content_hash))
        aug_av = np.stack([image_encoder.encode(augment(demo.agentview_rgb, rng)) for _ in range(n_aug)], axis=1)
        aug_eih = np.stack([image_encoder.encode(augment(demo.eye_in_hand_rgb, rng)) for _ in range(n_aug)], axis=1)
    return EncodedDemo(
        content_hash=content_hash,
        description=description,
        language_emb=np.asarray(language_emb, np.float32),
        agentview_emb=np.asarray(agentview, np.float32),
        eye_in_hand_emb=np.asarray(eye_in_hand, np.float32),
        joint_states=demo.joint_states,
        gripper_states=demo.gripper_states,
        ee_pos=demo.ee_pos,
        ee_ori=demo.ee_ori,
        actions=demo.actions,
        stage=int(stage),
        source_file=source_file,
        source_demo=str(demo.key or "?"),
        suite=demo.suite,
        gt_task=gt_task_label(demo.suite, demo.task_name),
        image_encoder_id=embedding_source_id(image_encoder.encoder_id, render_profile),
        language_encoder_id=language_encoder.encoder_id,
        agentview_aug=aug_av,
        eye_in_hand_aug=aug_eih,
        # Encoders that declare no bound (test fakes, future ones) store as floats only.
        image_value_range=getattr(image_encoder, "output_range", None),
    )


@dataclass
class IngestReport:
    """What one ingest call did."""

    files: list[str]
    stage: int
    demos_seen: int = 0
    demos_added: int = 0
    demos_skipped: int = 0  #: already in the store (same content hash)
    frames_added: int = 0
    added_ids: list[str] = field(default_factory=list)
    skipped_ids: list[str] = field(default_factory=list)
    encode_seconds: float = 0.0
    write_seconds: float = 0.0
    seconds: float = 0.0
    image_encoder_id: str = ""
    language_encoder_id: str = ""

    @property
    def frames_per_s(self) -> float:
        return self.frames_added / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        return (f"stage {self.stage}: {self.demos_added} demos added ({self.frames_added} frames), "
                f"{self.demos_skipped} already present, {self.seconds:.1f} s "
                f"({self.frames_per_s:.1f} frames/s; encode {self.encode_seconds:.1f} s, "
                f"write {self.write_seconds:.1f} s)")


def _check_encoders_against_store(store: MemoryStore, image_encoder: Any, language_encoder: Any,
                                  render_profile: str = "full") -> None:
    store.check_encoders(embedding_source_id(image_encoder.encoder_id, render_profile), language_encoder.encoder_id)
    dims = store.dims()
    if dims is not None:
        if int(image_encoder.dim) != dims["agentview"]:
            raise EncoderMismatchError(
                f"image encoder {image_encoder.encoder_id!r} gives {image_encoder.dim}-d vectors; "
                f"store {store.uri!r} holds {dims['agentview']}-d"
            )
        if int(language_encoder.dim) != dims["language"]:
            raise EncoderMismatchError(
                f"language encoder {language_encoder.encoder_id!r} gives {language_encoder.dim}-d "
                f"vectors; store {store.uri!r} holds {dims['language']}-d"
            )


def _iter_demos(path: str):
    return iter_demo_file(path)


def render_profile_of_files(paths: Sequence[str | os.PathLike]) -> str:
    """The one render profile id the demo files of ``paths`` were drawn with (``full`` for files
    that record none, such as LIBERO's own).  ``ValidationError`` if they differ: frames of two
    profiles never go into one call (the store refuses to mix them anyway)."""
    found = {str(p): profile_of_generation(read_demo_file_meta(p).generation) for p in paths}
    profiles = sorted(set(found.values()))
    if len(profiles) > 1:
        listing = ", ".join(f"{Path(p).name}: {v}" for p, v in found.items())
        raise ValidationError(f"demo files rendered with different profiles ({listing}); ingest them into separate stores")
    return profiles[0] if profiles else "full"


def validate_demo_files(paths: Sequence[str | os.PathLike]) -> dict[str, int]:
    """Read and validate every demo of every file; the number of demos per file, in order.

    Raises the first bad file's error (``DemoFileError`` / ``ValidationError``, naming the file)
    before anything is encoded or written, so a caller can refuse a whole call on one bad demo.
    """
    return {str(path): sum(1 for _ in _iter_demos(str(path))) for path in paths}


def ingest_demo_files(
    paths: Sequence[str | os.PathLike],
    store: MemoryStore,
    image_encoder: Any,
    language_encoder: Any,
    *,
    stage: int,
    seed: int = 0,
    paraphraser: Any = "template",
    augmenter: Augmenter | None = None,
    write_batch: int = 8,
    progress: bool = True,
    validated: Mapping[str, int] | None = None,
) -> IngestReport:
    """Encode the demos of ``paths`` into ``store`` as arrival ``stage``.

    Demos are written ``write_batch`` at a time (one commit each; every demo still appears
    whole or not at all); a crash loses at most the uncommitted batch, which a re-run redoes.

    Idempotent: a demo whose content hash is stored is skipped without encoding.  ``seed`` fixes
    each demo's paraphrased description (with its content hash); ``paraphraser`` is a
    ``pipeline.language.paraphrase`` provider name or object.  The files' render profile is read
    first (one per call); encoders and profile are checked against the store before any demo is
    read; every demo of every file is read and validated before anything is
    encoded or written (one bad demo anywhere in ``paths`` writes nothing).  ``validated``: the
    demo counts ``validate_demo_files`` returned for these paths, from a caller that validated them
    already (the files are then not read an extra time here).
    """
    if not isinstance(stage, (int, np.integer)) or stage < 0:
        raise ValidationError(f"stage must be an int >= 0; got {stage!r}")
    profile = render_profile_of_files(paths)
    _check_encoders_against_store(store, image_encoder, language_encoder, profile)
    store.clean_orphans()
    report = IngestReport(files=[str(p) for p in paths], stage=int(stage),
                          image_encoder_id=embedding_source_id(image_encoder.encoder_id, profile),
                          language_encoder_id=language_encoder.encoder_id)
    start = time.perf_counter()
    # Every demo of every file is read and validated before anything is encoded or written: a bad
    # demo anywhere in the input (truncated file, NaN actions, missing key) must write nothing,
    # not the write batches of valid demos before it.
    counts = validated if validated is not None else validate_demo_files(paths)
    total = sum(counts[str(path)] for path in paths)
    present = store.content_hashes()
    bar = tqdm(total=total, desc=f"ingest stage {stage}", unit="demo", disable=not progress)
    pending: list[EncodedDemo] = []

    def flush() -> None:
        t0 = time.perf_counter()
        written = store.add_demos(pending)
        report.write_seconds += time.perf_counter() - t0
        for encoded, added in zip(pending, written):
            if added:
                report.demos_added += 1
                report.frames_added += encoded.length
                report.added_ids.append(encoded.demo_id)
            else:  # a concurrent ingest stored it first
                report.demos_skipped += 1
                report.skipped_ids.append(encoded.demo_id)
        pending.clear()
        bar.set_postfix(added=report.demos_added, skipped=report.demos_skipped)

    try:
        for path in paths:
            for demo in _iter_demos(str(path)):
                report.demos_seen += 1
                content_hash = demo_content_hash(demo)
                if content_hash in present:
                    report.demos_skipped += 1
                    report.skipped_ids.append(_demo_id(content_hash))
                    bar.update(1)
                    continue
                t0 = time.perf_counter()
                pending.append(encode_demo(
                    demo, content_hash, image_encoder, language_encoder, stage=stage, seed=seed,
                    source_file=str(path), paraphraser=paraphraser, n_aug=store.n_aug,
                    augmenter=augmenter, render_profile=profile))
                report.encode_seconds += time.perf_counter() - t0
                present.add(content_hash)
                if len(pending) >= write_batch:
                    flush()
                bar.update(1)
        if pending:
            flush()
    finally:
        bar.close()
    if report.demos_added:
        store.optimize()
    report.seconds = time.perf_counter() - start
    return report


def _demo_id(content_hash: str) -> str:
    return demo_id_from_hash(content_hash)


def arrival_stream(store: MemoryStore, stage: int, seed: int) -> list[str]:
    """The demo ids of arrival ``stage`` in the order training sees them: shuffled by ``seed``.

    Depends only on the set of the stage's demo ids (sorted first) and the seed, never on task
    labels or on ingestion order.
    """
    ids = store.demo_ids(stage=stage)
    rng = np.random.default_rng(_stable_seed("arrival", seed, stage))
    return [ids[i] for i in rng.permutation(len(ids))]


def paraphraser_from_config(cfg: RunConfig) -> Any:
    """The paraphrase provider the run's StoreConfig names."""
    name = cfg.store.paraphraser
    if name == "template":
        return "template"
    kwargs: dict[str, Any] = {"seed": cfg.store.description_seed}
    if cfg.store.paraphraser_model_dir:
        kwargs["model_dir"] = cfg.store.paraphraser_model_dir
    return get_paraphraser(name, **kwargs)


def encoders_from_config(cfg: RunConfig, image_encoder: Any = None, language_encoder: Any = None) -> tuple[Any, Any]:
    """The given encoders, or for each one not given the one the run's EncoderConfig names."""
    if image_encoder is None:
        image_encoder = get_image_encoder(
            cfg.encoder.image_encoder, checkpoint=cfg.encoder.image_checkpoint,
            num_threads=cfg.encoder.num_threads, batch_size=cfg.encoder.batch_size)
    if language_encoder is None:
        language_encoder = get_language_encoder(
            cfg.encoder.language_encoder, num_threads=cfg.encoder.num_threads,
            batch_size=cfg.encoder.batch_size)
    return image_encoder, language_encoder


def ingest_from_config(
    paths: Sequence[str | os.PathLike],
    cfg: RunConfig,
    *,
    stage: int,
    progress: bool = True,
    store: MemoryStore | None = None,
    image_encoder: Any = None,
    language_encoder: Any = None,
    validated: Mapping[str, int] | None = None,
) -> IngestReport:
    """``ingest_demo_files`` with the store, encoders and paraphraser of a RunConfig."""
    if store is None:
        store = MemoryStore.from_config(cfg.store)
    image_encoder, language_encoder = encoders_from_config(cfg, image_encoder, language_encoder)
    return ingest_demo_files(paths, store, image_encoder, language_encoder, stage=stage,
                             seed=cfg.store.description_seed, paraphraser=paraphraser_from_config(cfg),
                             progress=progress, validated=validated)


def ingest_files_as_stages(
    paths: Sequence[str | os.PathLike],
    stages: Sequence[int],
    cfg: RunConfig,
    *,
    progress: bool = True,
    image_encoder: Any = None,
    language_encoder: Any = None,
) -> list[IngestReport]:
    """Ingest ``paths[i]`` as arrival ``stages[i]`` into the run's store; one report per file.

    Every demo of every file is validated before the store is opened, so one bad file writes
    nothing and creates no store.  A failure while encoding or writing (after validation) raises
    ``IngestError`` naming the failing file and what was committed before it: the reports of the
    earlier files, plus any whole write batches of the failing file (a re-run skips them by content
    hash).  A store this call created and left without a committed demo is removed again.
    The encoders (default: the config's) and the paraphraser are built once for all files, and
    each file is read once to validate and once to encode.
    """
    if len(paths) != len(stages):
        raise ValidationError(f"{len(paths)} file(s) but {len(stages)} stage(s)")
    counts = validate_demo_files(paths)
    image_encoder, language_encoder = encoders_from_config(cfg, image_encoder, language_encoder)
    paraphraser = paraphraser_from_config(cfg)
    uri = cfg.store.uri
    created = "://" not in uri and not Path(uri).exists()
    store = MemoryStore.from_config(cfg.store)
    reports: list[IngestReport] = []
    for path, stage in zip(paths, stages):
        try:
            reports.append(ingest_demo_files([path], store, image_encoder, language_encoder, stage=stage,
                                             seed=cfg.store.description_seed, paraphraser=paraphraser,
                                             progress=progress, validated=counts))
        except Exception as err:
            if created and store.stats()["demos"] == 0:
                shutil.rmtree(uri, ignore_errors=True)
            done = "; ".join(f"{r.files[0]} (stage {r.stage}): {r.demos_added} demos added" for r in reports)
            raise IngestError(
                f"ingest of {path} (stage {stage}) failed: {type(err).__name__}: {one_line(err)}. "
                + (f"Committed before it: {done}" if reports else "No earlier file was committed")
                + "; whole write batches of the failing file stay committed and a re-run skips them"
            ) from err
    return reports
