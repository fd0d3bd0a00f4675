"""Formats of the frame embeddings in the ``frames`` table: how an (N, D) float block is stored.

``float32`` and ``float16`` store the values as they are.  ``u8-sqrt`` and ``u5-sqrt`` store
``bits``-bit codes of the square root of each value's position in the image encoder's output range
[lo, hi], eight codes packed into ``bits`` bytes, and decode them with a 2**bits-entry table:

    code = round((2**bits - 1) * sqrt((x - lo) / (hi - lo)))      x' = lo + (hi - lo) * (code / (2**bits - 1))**2

Why this shape (measured on the powered libero_object store, docs/memory.md): pooled
EfficientNet-Lite0 activations are dense near 0 (37 % of agentview values are exactly 0, the median
non-zero value is ~0.5 of a [0, 6] range), so square-root companding spends the levels where the
values are, and halves the error of linear levels at the same bits.  The range is the encoder's
declared bound (``ImageEncoder.output_range``: a ReLU6 head gives [0, 6]), not fitted on data: a
per-dimension range fitted on the first stage clipped later stages (error 57 % of a dimension's std
at p95, against 18 % for the fixed range at 5 bits).  A value outside the range is refused, never
clipped.  Code 0 decodes to exactly ``lo``, so the exact zeros of a ReLU feature stay exact.

The format, the decoded width and the range of a quantised column are recorded in the column's
Arrow field metadata, so a store describes itself; ``column_layout`` reads them back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from pipeline.core.errors import StoreError, ValidationError
from pipeline.core.modes import VectorDtype

#: Rows encoded or decoded per block (bounds the uint64 temporaries of the bit packing).
_BLOCK_ROWS = 4096
#: Slack for values a float encoder puts a rounding error past its declared bound.
_RANGE_TOLERANCE = 1e-5


@dataclass(frozen=True)
class VectorFormat:
    """One storage format of frame embeddings (see the module docstring)."""

    name: str
    float_type: pa.DataType | None = None  # the stored type of a float format
    bits: int | None = None  # code width of a quantised format

    @property
    def quantised(self) -> bool:
        return self.bits is not None

    @property
    def value_type(self) -> pa.DataType:
        return pa.uint8() if self.quantised else self.float_type

    def column_width(self, dim: int) -> int:
        """Stored items per vector of ``dim`` values (bytes for a quantised format)."""
        if not self.quantised:
            return dim
        return _padded(dim) * self.bits // 8

    def bytes_per_vector(self, dim: int) -> int:
        return self.column_width(dim) * self.value_type.bit_width // 8

    def encode(self, values: np.ndarray, value_range: tuple[float, float] | None) -> np.ndarray:
        """(N, D) values -> (N, column_width(D)) stored items.  ``ValidationError`` for a value
        outside ``value_range`` (a quantised format needs one; float formats ignore it)."""
        values = np.asarray(values)
        if values.ndim != 2:
            raise ValidationError(f"{self.name}: expected (N, D) values; got shape {values.shape}")
        if not self.quantised:
            return values.astype(self.float_type.to_pandas_dtype(), copy=False)
        lo, hi = check_in_range(values, self.name, value_range, self.name)
        levels = (1 << self.bits) - 1
        n, dim = values.shape
        out = np.empty((n, self.column_width(dim)), np.uint8)
        for start in range(0, n, _BLOCK_ROWS):
            block = values[start:start + _BLOCK_ROWS].astype(np.float64)
            unit = np.clip((block - lo) / (hi - lo), 0.0, 1.0)
            codes = np.rint(np.sqrt(unit) * levels).astype(np.uint8)
            out[start:start + _BLOCK_ROWS] = pack_codes(codes, self.bits)
        return out

    def decode(self, stored: np.ndarray, dim: int, value_range: tuple[float, float] | None) -> np.ndarray:
        """(N, column_width(dim)) stored items -> (N, dim) float32."""
        stored = np.asarray(stored)
        if stored.ndim != 2 or stored.shape[1] != self.column_width(dim):
            raise StoreError(f"{self.name}: stored block of shape {stored.shape} does not hold "
                             f"{dim}-d vectors (width {self.column_width(dim)})")
        if not self.quantised:
            return stored.astype(np.float32, copy=False)
        lo, hi = _checked_range(self.name, value_range)
        levels = (1 << self.bits) - 1
        table = (lo + (hi - lo) * (np.arange(levels + 1) / levels) ** 2).astype(np.float32)
        out = np.empty((stored.shape[0], dim), np.float32)
        for start in range(0, stored.shape[0], _BLOCK_ROWS):
            codes = unpack_codes(stored[start:start + _BLOCK_ROWS], self.bits, dim)
            out[start:start + _BLOCK_ROWS] = table[codes]
        return out


#: One format per ``VectorDtype`` (the config's names for them).
VECTOR_FORMATS: dict[str, VectorFormat] = {
    VectorDtype.FLOAT32.value: VectorFormat(VectorDtype.FLOAT32.value, float_type=pa.float32()),
    VectorDtype.FLOAT16.value: VectorFormat(VectorDtype.FLOAT16.value, float_type=pa.float16()),
    VectorDtype.U8_SQRT.value: VectorFormat(VectorDtype.U8_SQRT.value, bits=8),
    VectorDtype.U5_SQRT.value: VectorFormat(VectorDtype.U5_SQRT.value, bits=5),
}


def get_vector_format(name: str) -> VectorFormat:
    """The format of a ``VectorDtype`` name; ``ValidationError`` listing the names otherwise."""
    if str(name) not in VECTOR_FORMATS:
        raise ValidationError(f"store dtype must be one of {list(VectorDtype.values())}; got {name!r}")
    return VECTOR_FORMATS[str(name)]


def _padded(dim: int) -> int:
    """``dim`` rounded up to a multiple of 8 (eight codes fill ``bits`` whole bytes)."""
    return -(-dim // 8) * 8


def check_in_range(values: np.ndarray, fmt_name: str, value_range: tuple[float, float] | None,
                   what: str) -> tuple[float, float]:
    """``ValidationError`` (naming ``what``) unless ``value_range`` is a valid range that holds every
    value (within a float rounding slack); returns the range as floats."""
    lo, hi = _checked_range(fmt_name, value_range)
    values = np.asarray(values)
    if values.size and (values.min() < lo - _RANGE_TOLERANCE or values.max() > hi + _RANGE_TOLERANCE):
        raise ValidationError(
            f"{what}: values span [{values.min():.6g}, {values.max():.6g}], outside the image encoder's "
            f"output range [{lo:g}, {hi:g}] ({fmt_name} refuses, never clips)")
    return lo, hi


def _checked_range(name: str, value_range: tuple[float, float] | None) -> tuple[float, float]:
    if value_range is None:
        raise ValidationError(f"store dtype {name!r} needs the image encoder's output range "
                              "(ImageEncoder.output_range); this encoder declares none: use float32 or float16")
    lo, hi = (float(v) for v in value_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and hi > lo):
        raise ValidationError(f"{name}: output range must be finite with hi > lo; got {value_range!r}")
    return lo, hi


def pack_codes(codes: np.ndarray, bits: int) -> np.ndarray:
    """(N, D) codes < 2**bits -> (N, padded(D) * bits / 8) bytes, eight codes per ``bits`` bytes,
    most significant first (zero-padded to a multiple of eight codes)."""
    if not 1 <= bits <= 8:
        raise ValidationError(f"code width must be 1..8 bits; got {bits}")
    n, dim = codes.shape
    if codes.size and int(codes.max()) >> bits:
        raise ValidationError(f"codes do not fit in {bits} bits (max {int(codes.max())})")
    if bits == 8:
        out = np.zeros((n, _padded(dim)), np.uint8)
        out[:, :dim] = codes
        return out
    padded = np.zeros((n, _padded(dim)), np.uint64)
    padded[:, :dim] = codes
    groups = padded.reshape(n, -1, 8)
    word = np.zeros(groups.shape[:2], np.uint64)
    for j in range(8):
        word |= groups[:, :, j] << np.uint64(bits * (7 - j))
    out = np.empty((*word.shape, bits), np.uint8)
    for k in range(bits):
        out[:, :, k] = (word >> np.uint64(8 * (bits - 1 - k))) & np.uint64(0xFF)
    return out.reshape(n, -1)


def unpack_codes(packed: np.ndarray, bits: int, dim: int) -> np.ndarray:
    """The inverse of ``pack_codes``: (N, padded(dim) * bits / 8) bytes -> (N, dim) uint8 codes."""
    if bits == 8:
        return np.ascontiguousarray(packed[:, :dim], dtype=np.uint8)
    n = packed.shape[0]
    groups = packed.reshape(n, -1, bits).astype(np.uint64)
    word = np.zeros(groups.shape[:2], np.uint64)
    for k in range(bits):
        word |= groups[:, :, k] << np.uint64(8 * (bits - 1 - k))
    mask = np.uint64((1 << bits) - 1)
    codes = np.empty((*word.shape, 8), np.uint8)
    for j in range(8):
        codes[:, :, j] = (word >> np.uint64(bits * (7 - j))) & mask
    return codes.reshape(n, -1)[:, :dim]


# -- column metadata -----------------------------------------------------------------------------

_FORMAT_KEY, _DIM_KEY, _RANGE_KEY = b"vector_format", b"vector_dim", b"value_range"


def column_metadata(fmt: VectorFormat, dim: int, value_range: tuple[float, float] | None) -> dict[bytes, bytes]:
    """The field metadata that records a quantised column's format, width and range (float
    formats need none: their Arrow type says it all)."""
    if not fmt.quantised:
        return {}
    lo, hi = _checked_range(fmt.name, value_range)
    return {_FORMAT_KEY: fmt.name.encode(), _DIM_KEY: str(int(dim)).encode(),
            _RANGE_KEY: f"{lo!r} {hi!r}".encode()}


@dataclass(frozen=True)
class ColumnLayout:
    """What a frames embedding column holds: its format, the decoded width of one vector (a float
    column: its whole width) and the value range."""

    format: VectorFormat
    dim: int
    value_range: tuple[float, float] | None


def column_layout(field: pa.Field) -> ColumnLayout:
    """Read a vector column's layout from its Arrow field (type and metadata)."""
    if not pa.types.is_fixed_size_list(field.type):
        raise StoreError(f"column {field.name!r} is {field.type}, not a fixed-size vector")
    meta = field.metadata or {}
    if _FORMAT_KEY in meta:
        fmt = get_vector_format(meta[_FORMAT_KEY].decode())
        lo, hi = (float(v) for v in meta[_RANGE_KEY].decode().split())
        layout = ColumnLayout(fmt, int(meta[_DIM_KEY]), (lo, hi))
        if field.type.list_size % fmt.column_width(layout.dim):  # augmented columns hold several
            raise StoreError(f"column {field.name!r}: {fmt.name} of {layout.dim}-d vectors needs a "
                             f"multiple of width {fmt.column_width(layout.dim)}, the column has "
                             f"{field.type.list_size}")
        return layout
    for fmt in VECTOR_FORMATS.values():
        if not fmt.quantised and fmt.float_type == field.type.value_type:
            return ColumnLayout(fmt, field.type.list_size, None)
    raise StoreError(f"column {field.name!r} has unsupported value type {field.type.value_type}")
