"""store.codec: bit packing, square-root-companded codes, column metadata, and quantised stores."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa
import pytest

from pipeline.core.config import StoreConfig
from pipeline.core.errors import EncoderMismatchError, StoreError, ValidationError
from pipeline.cli.app import main as lifelong
from pipeline.lifelong.episode import embedding_input_coder
from pipeline.lifelong.loop import store_embedding_format
from store.codec import VECTOR_FORMATS, column_layout, get_vector_format, pack_codes, unpack_codes
from store.convert import convert_store
from store.memory import MemoryStore
from store.schema import frames_schema
from tests.factories import DV, DW, make_encoded_demo

RANGE = (0.0, 6.0)


@pytest.mark.parametrize("bits", range(1, 9))
@pytest.mark.parametrize("dim", [1, 8, 13, 1280])
def test_pack_unpack_round_trip(bits: int, dim: int) -> None:
    codes = np.random.default_rng(bits * 100 + dim).integers(0, 1 << bits, size=(7, dim)).astype(np.uint8)
    packed = pack_codes(codes, bits)
    assert packed.shape == (7, -(-dim // 8) * bits)
    np.testing.assert_array_equal(unpack_codes(packed, bits, dim), codes)


def test_pack_refuses_codes_wider_than_bits() -> None:
    with pytest.raises(ValidationError, match="5 bits"):
        pack_codes(np.full((1, 8), 32, np.uint8), 5)


@pytest.mark.parametrize("name", ["u8-sqrt", "u5-sqrt"])
def test_quantised_error_is_half_a_level_in_the_sqrt_domain(name: str) -> None:
    fmt = get_vector_format(name)
    levels = (1 << fmt.bits) - 1
    x = np.random.default_rng(0).uniform(*RANGE, size=(300, 37)).astype(np.float32)
    x[:, 0], x[:, 1] = 0.0, 6.0  # the ends of the range are levels
    stored = fmt.encode(x, RANGE)
    assert stored.dtype == np.uint8 and stored.shape == (300, fmt.column_width(37))
    y = fmt.decode(stored, 37, RANGE)
    assert y.dtype == np.float32 and y.shape == x.shape
    gap = np.abs(np.sqrt(y / 6.0) - np.sqrt(x / 6.0))
    assert gap.max() <= 0.5 / levels + 1e-6
    assert (y[:, 0] == 0.0).all() and np.allclose(y[:, 1], 6.0)


def test_sqrt_levels_are_denser_near_the_bottom_of_the_range() -> None:
    fmt = get_vector_format("u5-sqrt")
    x = np.linspace(0, 6, 2001, dtype=np.float32)[None]
    err = np.abs(fmt.decode(fmt.encode(x, RANGE), x.shape[1], RANGE) - x)[0]
    assert err[:200].max() < err[-200:].max() / 3  # values near 0 are kept finer than values near 6


def test_float_formats_store_values_as_they_are() -> None:
    x = np.random.default_rng(1).normal(size=(4, 9)).astype(np.float32)
    for name in ("float32", "float16"):
        fmt = get_vector_format(name)
        np.testing.assert_allclose(fmt.decode(fmt.encode(x, None), 9, None), x, rtol=1e-3)
        assert fmt.column_width(9) == 9


def test_bytes_per_vector_of_each_format() -> None:
    widths = {name: fmt.bytes_per_vector(1280) for name, fmt in VECTOR_FORMATS.items()}
    assert widths == {"float32": 5120, "float16": 2560, "u8-sqrt": 1280, "u5-sqrt": 800}


@pytest.mark.parametrize("value_range, match", [
    (None, "output range"), ((6.0, 0.0), "hi > lo"), ((0.0, float("inf")), "finite")])
def test_quantised_formats_need_a_valid_range(value_range, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        get_vector_format("u5-sqrt").encode(np.zeros((1, 4)), value_range)


def test_values_outside_the_range_are_refused_not_clipped() -> None:
    with pytest.raises(ValidationError, match="outside the image encoder's output range"):
        get_vector_format("u8-sqrt").encode(np.array([[0.0, 6.5]]), RANGE)


def test_unknown_dtype_is_one_clear_error() -> None:
    with pytest.raises(ValidationError, match="store dtype must be one of"):
        get_vector_format("int3")
    with pytest.raises(ValidationError, match="store.dtype"):
        StoreConfig(dtype="int3")
    assert StoreConfig(dtype="u5-sqrt").dtype == "u5-sqrt"


def test_schema_metadata_describes_a_quantised_column() -> None:
    schema = frames_schema(1280, 1280, 2, "u5-sqrt", RANGE)
    for column in ("agentview_emb", "eye_in_hand_emb"):
        layout = column_layout(schema.field(column))
        assert (layout.format.name, layout.dim, layout.value_range) == ("u5-sqrt", 1280, RANGE)
        assert schema.field(column).type.list_size == 800
    assert schema.field("agentview_aug").type.list_size == 1600
    float_layout = column_layout(frames_schema(16, 8).field("agentview_emb"))
    assert (float_layout.format.name, float_layout.dim, float_layout.value_range) == ("float32", 16, None)


def test_column_layout_refuses_a_width_that_contradicts_its_metadata() -> None:
    field = frames_schema(16, 8, 0, "u5-sqrt", RANGE).field("agentview_emb")
    wrong = pa.field(field.name, pa.list_(pa.uint8(), 9), metadata=field.metadata)
    with pytest.raises(StoreError, match="multiple of width 10"):
        column_layout(wrong)


# -- quantised stores ----------------------------------------------------------------------------


def bounded_demo(i: int, *, n_aug: int = 0, value_range=RANGE, **kw):
    """make_encoded_demo with embeddings in [0, 6] (a ReLU6 encoder's) and their range declared."""
    demo = make_encoded_demo(i, n_aug=n_aug, **kw)
    rng = np.random.default_rng(i)

    def bounded(a):
        return None if a is None else rng.uniform(0, 6, size=a.shape).astype(np.float32)

    return dataclasses.replace(
        demo, agentview_emb=bounded(demo.agentview_emb), eye_in_hand_emb=bounded(demo.eye_in_hand_emb),
        agentview_aug=bounded(demo.agentview_aug), eye_in_hand_aug=bounded(demo.eye_in_hand_aug),
        image_value_range=value_range)


@pytest.mark.parametrize("n_aug", [0, 2])
def test_quantised_store_round_trip(tmp_path, n_aug: int) -> None:
    demos = [bounded_demo(i, n_aug=n_aug) for i in range(3)]
    store = MemoryStore.open(tmp_path / "m", dtype="u5-sqrt", n_aug=n_aug)
    assert store.add_demos(demos) == [True] * 3
    again = MemoryStore.open(tmp_path / "m", create=False)  # the layout comes from the tables
    assert again.dtype == "u5-sqrt" and again.n_aug == n_aug
    assert again.dims() == {"agentview": DV, "eye_in_hand": DW, "language": demos[0].language_emb.shape[0]}
    assert again.tables.value_range() == RANGE
    frames = again.load_frames([d.demo_id for d in demos])
    fmt = get_vector_format("u5-sqrt")
    by_id = {d.demo_id: d for d in demos}
    for demo_id, rows in frames.demo_slices().items():
        want = by_id[demo_id]
        for got, ref in ((frames.agentview[rows], want.agentview_emb),
                         (frames.eye_in_hand[rows], want.eye_in_hand_emb)):
            np.testing.assert_array_equal(got, fmt.decode(fmt.encode(ref, RANGE), ref.shape[1], RANGE))
        if n_aug:
            assert frames.agentview_aug[rows].shape == want.agentview_aug.shape
            ref = want.agentview_aug.reshape(-1, DV)
            np.testing.assert_array_equal(frames.agentview_aug[rows].reshape(-1, DV),
                                          fmt.decode(fmt.encode(ref, RANGE), DV, RANGE))
        np.testing.assert_allclose(frames.actions[rows], want.actions, rtol=1e-6)
    # the per-demo retrieval vectors stay float32: the scene key is the unquantised first frame
    key = again.arrow_table("demos", ["demo_id", "scene_key"]).to_pylist()
    assert {r["demo_id"]: np.float32(r["scene_key"][0]) for r in key}[demos[0].demo_id] == \
        demos[0].agentview_emb[0, 0]


def test_quantised_store_is_smaller(tmp_path) -> None:
    sizes = {}
    for dtype in ("float32", "u5-sqrt"):
        store = MemoryStore.open(tmp_path / dtype, dtype=dtype)
        store.add_demos([bounded_demo(i, dv=1280, dw=1280, T=20) for i in range(2)])
        sizes[dtype] = store.stats()["bytes_per_frame"]
    assert sizes["float32"] / sizes["u5-sqrt"] > 5


def test_quantised_store_refuses_to_mix(tmp_path) -> None:
    uri = tmp_path / "m"
    MemoryStore.open(uri, dtype="u5-sqrt").add_demos([bounded_demo(0)])
    with pytest.raises(StoreError, match="u5-sqrt"):
        MemoryStore.open(uri, dtype="float32")
    store = MemoryStore.open(uri)
    with pytest.raises(EncoderMismatchError, match="output range"):
        store.add_demos([bounded_demo(1, value_range=(0.0, 1.0))])
    with pytest.raises(ValidationError, match="declares none"):
        store.add_demos([bounded_demo(2, value_range=None)])
    too_big = bounded_demo(3)
    too_big.agentview_emb[0, 0] = 7.0
    with pytest.raises(ValidationError, match="outside the image encoder's output range"):
        store.add_demos([bounded_demo(4), too_big])
    assert len(store) == 1  # one bad demo in a batch writes none


def test_new_quantised_store_needs_a_bounded_encoder(tmp_path) -> None:
    store = MemoryStore.open(tmp_path / "m", dtype="u8-sqrt")
    with pytest.raises(ValidationError, match="declares none"):
        store.add_demos([make_encoded_demo(0)])
    assert len(store) == 0


# -- conversion ----------------------------------------------------------------------------------


@pytest.mark.parametrize("n_aug", [0, 2])
def test_convert_keeps_ids_and_codes_what_ingest_would(tmp_path, n_aug: int) -> None:
    demos = [bounded_demo(i, n_aug=n_aug, stage=i % 2) for i in range(5)]
    src = MemoryStore.open(tmp_path / "f32", n_aug=n_aug)
    src.add_demos(demos)
    dst = MemoryStore.open(tmp_path / "u5", dtype="u5-sqrt", n_aug=n_aug)
    assert convert_store(src, dst, value_range=RANGE, demos_per_commit=2) == 5
    ingested = MemoryStore.open(tmp_path / "ingested", dtype="u5-sqrt", n_aug=n_aug)
    ingested.add_demos(demos)
    assert dst.demo_ids() == src.demo_ids() and dst.stages() == src.stages()
    ids = dst.demo_ids()
    a, b = dst.load_frames(ids), ingested.load_frames(ids)
    for name in ("agentview", "eye_in_hand", "actions", "joint_states", "agentview_aug"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    cols = ["demo_id", "description", "stage", "gt_task", "scene_key", "language_emb"]
    assert dst.arrow_table("demos", cols).sort_by("demo_id").to_pylist() == \
        ingested.arrow_table("demos", cols).sort_by("demo_id").to_pylist()
    assert convert_store(src, dst, value_range=RANGE) == 0  # a rerun resumes: nothing left
    one_stage = MemoryStore.open(tmp_path / "stage1", n_aug=n_aug)
    assert convert_store(src, one_stage, demo_ids=src.demo_ids(stage=1)) == 2
    assert one_stage.demo_ids() == src.demo_ids(stage=1)
    with pytest.raises(StoreError, match="not in"):
        convert_store(src, one_stage, demo_ids=["demo-absent"])


def test_convert_refusals(tmp_path) -> None:
    src = MemoryStore.open(tmp_path / "f32")
    src.add_demos([bounded_demo(0)])
    with pytest.raises(StoreError, match="same store"):
        convert_store(src, MemoryStore.open(tmp_path / "f32"))
    with pytest.raises(ValidationError, match="declares none"):
        convert_store(src, MemoryStore.open(tmp_path / "u8", dtype="u8-sqrt"))
    coded = MemoryStore.open(tmp_path / "u5", dtype="u5-sqrt")
    convert_store(src, coded, value_range=RANGE)
    with pytest.raises(StoreError, match="coded for the range"):
        convert_store(coded, MemoryStore.open(tmp_path / "u8b", dtype="u8-sqrt"), value_range=(0.0, 1.0))


def test_convert_cli(tmp_path, capsys) -> None:
    src = MemoryStore.open(tmp_path / "f32")
    src.add_demos([bounded_demo(i) for i in range(3)])
    out = tmp_path / "u5"
    assert lifelong(["memory", "convert", "--store", src.uri, "--out", str(out), "--dtype", "u5-sqrt",
                     "--value-range", "0", "6"]) == 0
    printed = capsys.readouterr().out
    assert "wrote 3 demos" in printed and "u5-sqrt" in printed
    assert MemoryStore.open(out, create=False).demo_ids() == src.demo_ids()
    assert lifelong(["memory", "convert", "--store", src.uri, "--out", str(out), "--dtype", "float16"]) == 1
    assert "u5-sqrt" in capsys.readouterr().err  # the destination holds another format: one line


# -- a policy trained on a coded memory codes its live inputs ----------------------------------


def test_policy_trained_on_a_coded_memory_codes_its_rollout_inputs(tmp_path) -> None:

    coded = MemoryStore.open(tmp_path / "u5", dtype="u5-sqrt")
    coded.add_demos([bounded_demo(0)])
    meta = store_embedding_format(coded)
    assert meta == {"embedding_format": "u5-sqrt", "embedding_value_range": [0.0, 6.0]}
    coder = embedding_input_coder(meta)
    live = np.random.default_rng(3).uniform(0, 6, size=(2, DV)).astype(np.float32)
    fmt = get_vector_format("u5-sqrt")
    np.testing.assert_array_equal(coder(live), fmt.decode(fmt.encode(live, RANGE), DV, RANGE))
    plain = MemoryStore.open(tmp_path / "f32")
    plain.add_demos([bounded_demo(1)])
    assert embedding_input_coder(store_embedding_format(plain)) is None
    assert embedding_input_coder({}) is None  # checkpoints from before formats were recorded
