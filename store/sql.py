"""Read-only DuckDB SQL over the memory's tables (``demos``, ``frames``) by name.

Three independent layers keep a query read-only:

1. DuckDB's own parser (``duckdb.extract_statements``): exactly one statement, of type SELECT
   (so INSERT/UPDATE/DELETE/CREATE/DROP/ALTER/COPY/ATTACH/INSTALL/LOAD/PRAGMA/SET/CALL/EXPORT
   ... are refused by statement type, not by a regex).
2. DuckDB's serialized syntax tree (``json_serialize_sql``): every table reference must be
   ``demos``, ``frames`` or a CTE of the query (no quoted file paths, no other catalogs), table
   functions must be in a short allowlist (no ``read_csv``/``read_parquet``/``glob``/...), query
   nodes must be reading ones (no DELETE/INSERT/UPDATE inside a CTE), and a denylist of scalar
   functions that read files or the environment is refused.
3. The DuckDB connection runs with ``enable_external_access = false`` and a locked
   configuration, so even a construct the checks above missed cannot touch the file system.

The tables (a store's ``store.tables.StoreTables``, ``MemoryStore.tables``) are handed to DuckDB
as Arrow tables of committed rows only (frames that a demos row names), read as one consistent
snapshot (``committed_snapshot``), projected to the columns the query uses when it has no ``*``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.core.errors import ReadOnlyViolation, SqlError, ValidationError, one_line
from store.schema import DEMOS_TABLE, FRAMES_TABLE
from store.tables import StoreTables

TABLES = (DEMOS_TABLE, FRAMES_TABLE)

#: Table functions a read-only query may use (they make rows, they read nothing).
ALLOWED_TABLE_FUNCTIONS = frozenset({"range", "generate_series", "unnest"})

#: Query nodes a read-only query may contain.  DuckDB accepts data-modifying CTEs
#: (``WITH d AS (DELETE FROM demos RETURNING *) SELECT ...``), which parse as a SELECT statement.
ALLOWED_QUERY_NODES = frozenset({"SELECT_NODE", "SET_OPERATION_NODE", "RECURSIVE_CTE_NODE", "CTE_NODE"})

#: Scalar functions that read files, the environment or the settings of the process.
DENIED_FUNCTIONS = frozenset({
    "read_text", "read_blob", "read_csv", "read_csv_auto", "read_parquet", "parquet_scan",
    "read_json", "read_json_auto", "read_json_objects", "read_ndjson", "glob", "getenv",
    "sniff_csv", "parquet_metadata", "parquet_schema", "parquet_file_metadata", "parquet_kv_metadata",
    "iceberg_scan", "delta_scan", "sqlite_scan", "postgres_scan", "mysql_scan", "install_extension",
    "load_extension", "query", "query_table",
})


def _walk(node: Any) -> Iterator[dict]:
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from _walk(value)


def _cte_names(tree: Any) -> set[str]:
    names: set[str] = set()
    for node in _walk(tree):
        cte_map = node.get("cte_map")
        if isinstance(cte_map, dict):
            for entry in cte_map.get("map", []):
                if isinstance(entry, dict) and "key" in entry:
                    names.add(str(entry["key"]).lower())
    return names


def check_read_only(query: str) -> dict:
    """Raise ``ReadOnlyViolation`` unless ``query`` is one SELECT over the memory's tables.

    Returns what the query references: {"tables": set, "columns": set | None (None = all)}.
    """
    if not isinstance(query, str) or not query.strip():
        raise ValidationError("empty SQL query")
    try:
        statements = duckdb.extract_statements(query)
    except duckdb.Error as err:
        raise ValidationError(f"SQL does not parse: {one_line(err)}") from None
    if len(statements) != 1:
        raise ReadOnlyViolation(f"exactly one SQL statement is allowed; got {len(statements)}")
    try:
        kind = statements[0].type
    except ValueError:  # a statement type the Python enum cannot name (e.g. UPDATE EXTENSIONS)
        raise ReadOnlyViolation("only SELECT queries are allowed on the memory (read-only); got a statement "
                                "of a type this DuckDB client cannot name") from None
    if kind != duckdb.StatementType.SELECT:
        raise ReadOnlyViolation(
            f"only SELECT queries are allowed on the memory (read-only); got a {kind.name} statement"
        )
    serialized = duckdb.execute("SELECT json_serialize_sql(?)", [query]).fetchone()[0]
    tree = json.loads(serialized)
    if tree.get("error"):
        raise ReadOnlyViolation(f"query cannot be inspected: {tree.get('error_message', tree)}")
    ctes = _cte_names(tree)
    tables: set[str] = set()
    columns: set[str] | None = set()
    for node in _walk(tree):
        kind_ = node.get("type")
        if isinstance(kind_, str) and kind_.endswith("_NODE") and kind_ not in ALLOWED_QUERY_NODES:
            raise ReadOnlyViolation(f"only reading queries are allowed on the memory; the query contains a "
                                    f"{kind_.removesuffix('_NODE').replace('_', ' ')}")
        if kind_ == "BASE_TABLE":
            name = str(node.get("table_name", "")).lower()
            if node.get("catalog_name") or node.get("schema_name"):
                raise ReadOnlyViolation(
                    f"qualified table {node.get('catalog_name')}.{node.get('schema_name')}.{name} "
                    f"is not allowed; tables: {', '.join(TABLES)}"
                )
            if name in ctes:
                continue
            if name not in TABLES:
                raise ReadOnlyViolation(f"unknown table {name!r} (files are not readable); "
                                        f"tables: {', '.join(TABLES)}")
            tables.add(name)
        elif kind_ == "TABLE_FUNCTION":
            function = node.get("function", {}).get("function_name", "?").lower()
            if function not in ALLOWED_TABLE_FUNCTIONS:
                raise ReadOnlyViolation(f"table function {function}() is not allowed on the memory; "
                                        f"allowed: {', '.join(sorted(ALLOWED_TABLE_FUNCTIONS))}")
        elif node.get("class") == "FUNCTION":
            function = str(node.get("function_name", "")).lower()
            if function in DENIED_FUNCTIONS:
                raise ReadOnlyViolation(f"function {function}() reads files or the environment; refused")
        elif node.get("class") in ("STAR", "COLUMNS") or kind_ in ("STAR", "COLUMNS"):
            columns = None
        elif kind_ == "COLUMN_REF" and columns is not None:
            columns.update(str(part) for part in node.get("column_names", []))
        if columns is not None and isinstance(node.get("using_columns"), list):
            columns.update(str(c) for c in node["using_columns"])
    return {"tables": tables, "columns": columns}


def _connection() -> duckdb.DuckDBPyConnection:
    return duckdb.connect(config={"enable_external_access": False, "lock_configuration": True})


def run_sql_arrow(tables: StoreTables, query: str) -> pa.Table:
    """Run a read-only query over a store's tables (``MemoryStore.tables``); the result as Arrow."""
    refs = check_read_only(query)
    try:
        try:
            return _execute(tables, query, refs["tables"], refs["columns"])
        except duckdb.BinderException:
            if refs["columns"] is None:
                raise
            # The column projection missed a reference the syntax tree spells differently: run on
            # whole tables (slower, same result).
            return _execute(tables, query, refs["tables"], None)
    except duckdb.Error as err:  # binds or runs badly: unknown column, failed cast, division by zero
        raise SqlError(f"SQL error: {one_line(err)}") from None


def committed_snapshot(tables: StoreTables, wanted: dict[str, list[str] | None]) -> dict[str, pa.Table]:
    """The tables named in ``wanted`` (name -> columns, None = all) as of one moment.

    The demos rows are read once, first; frames are read after them and kept only where those
    rows name their write id.  A frame is written before its demos row, so every demo of the
    snapshot has all its frames and no frame lacks its demo, even while an ingest appends.
    """
    demo_columns = wanted.get(DEMOS_TABLE) or tables.table(DEMOS_TABLE).schema.names
    demos = tables.table(DEMOS_TABLE).search().select(sorted({*demo_columns, "write_id"})).limit(None).to_arrow()
    out = {}
    if DEMOS_TABLE in wanted:
        out[DEMOS_TABLE] = demos.select(list(demo_columns))
    if FRAMES_TABLE in wanted:
        frame_columns = wanted[FRAMES_TABLE] or tables.table(FRAMES_TABLE).schema.names
        frames = (tables.table(FRAMES_TABLE).search().select(sorted({*frame_columns, "write_id"}))
                  .limit(None).to_arrow())
        committed = pc.is_in(frames["write_id"], value_set=demos["write_id"].combine_chunks())
        out[FRAMES_TABLE] = frames.filter(committed).select(list(frame_columns))
    return out


def _execute(tables: StoreTables, query: str, names: set[str], columns: set[str] | None) -> pa.Table:
    con = _connection()
    try:
        wanted: dict[str, list[str] | None] = {}
        for name in sorted(names):
            schema_names = tables.table(name).schema.names
            wanted[name] = None
            if columns is not None:
                wanted[name] = [c for c in schema_names if c in columns] or schema_names[:1]
        for name, table in committed_snapshot(tables, wanted).items():
            con.register(name, table)
        relation = con.sql(query)
        return relation.to_arrow_table() if hasattr(relation, "to_arrow_table") else relation.arrow()
    except duckdb.PermissionException as err:
        raise ReadOnlyViolation(f"query tried to reach outside the memory: {err}") from None
    finally:
        con.close()


def run_sql(tables: StoreTables, query: str):
    """Run a read-only query; the result as a pandas DataFrame."""
    return run_sql_arrow(tables, query).to_pandas()


def format_result(table: pa.Table, max_rows: int = 50, max_vector: int = 4) -> str:
    """A printable table; long vectors are shown as their first values and their width."""
    frame = table.slice(0, max_rows).to_pandas()
    for name in frame.columns:
        field = table.schema.field(name)
        if pa.types.is_fixed_size_list(field.type) or pa.types.is_list(field.type):
            frame[name] = frame[name].map(
                lambda v: "[" + ", ".join(f"{x:.3g}" for x in list(v)[:max_vector])
                + (f", ... ({len(v)})]" if len(v) > max_vector else "]") if v is not None else "null"
            )
    text = frame.to_string(index=False)
    if table.num_rows > max_rows:
        text += f"\n... {table.num_rows - max_rows} more rows ({table.num_rows} in all)"
    return text


def write_result(table: pa.Table, *, csv: str | None = None, parquet: str | None = None) -> None:
    """Write a result table to CSV and/or Parquet (by this process, not by DuckDB)."""
    if parquet:
        pq.write_table(table, parquet)
    if csv:
        frame = table.to_pandas()
        for name in frame.columns:
            if pa.types.is_fixed_size_list(table.schema.field(name).type) or pa.types.is_list(
                table.schema.field(name).type
            ):
                frame[name] = frame[name].map(lambda v: json.dumps([float(x) for x in v]) if v is not None else "")
        frame.to_csv(csv, index=False)
