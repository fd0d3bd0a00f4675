"""Arrow conversion and LanceDB filter expressions for the store's tables.

Rows are built here from validated numpy arrays (``fixed_size_list``) and checked once more before
an append (``assert_complete``: LanceDB would silently fill a missing nullable column with nulls);
vector columns are read back as (N, width) arrays (``to_numpy``, which refuses null rows).
``sql_str`` / ``in_list`` quote values into the SQL filter strings LanceDB takes.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from pipeline.core.errors import StoreError, ValidationError


def sql_str(value: str) -> str:
    """``value`` as a quoted SQL string literal."""
    return "'" + value.replace("'", "''") + "'"


def in_list(column: str, values: Iterable[str]) -> str:
    """The filter ``column IN ('a', 'b', ...)``."""
    return f"{column} IN ({', '.join(sql_str(v) for v in values)})"


def fixed_size_list(values: np.ndarray, width: int, value_type: pa.DataType) -> pa.FixedSizeListArray:
    """(N, width) (or N * width flat) values as a fixed-size-list column of ``value_type``."""
    flat = np.ascontiguousarray(values).reshape(-1).astype(value_type.to_pandas_dtype(), copy=False)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat, type=value_type), width)


def to_numpy(column: pa.ChunkedArray | pa.Array, width: int, dtype: type = np.float32) -> np.ndarray:
    """A fixed-size-list column -> (N, width) of ``dtype`` (float32 unless asked otherwise)."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks() if column.num_chunks else pa.array([], type=column.type)
    if column.null_count:
        raise StoreError(f"vector column has {column.null_count} null rows")
    flat = column.flatten().to_numpy(zero_copy_only=False)
    return flat.reshape(-1, width).astype(dtype, copy=False)


def assert_complete(table: pa.Table, schema: pa.Schema, what: str) -> pa.Table:
    """Refuse a batch that misses a column or holds a null (LanceDB would silently accept nulls)."""
    missing = [f.name for f in schema if f.name not in table.column_names]
    if missing:
        raise ValidationError(f"{what}: missing column(s) {missing}")
    for name in table.column_names:
        if table.column(name).null_count:
            raise ValidationError(f"{what}: column {name!r} has {table.column(name).null_count} nulls")
    return table.select(schema.names).cast(schema)
