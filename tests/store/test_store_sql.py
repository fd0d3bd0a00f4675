"""Read-only SQL over the memory (DuckDB on the Lance tables) and the `memory` CLI."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from pipeline.cli.app import main as lifelong
from pipeline.core.errors import ReadOnlyViolation, SqlError, ValidationError
from pipeline.cli.memory import main as store_cli
from store.memory import MemoryStore
from store.sql import check_read_only
from tests.factories import DV, make_encoded_demo


@pytest.fixture
def store(tmp_path) -> MemoryStore:
    store = MemoryStore.open(tmp_path / "memory")
    store.add_demos([make_encoded_demo(i, T=2 + i % 3, stage=i // 4) for i in range(8)])
    return store


def test_select_queries(store):
    per_task = store.sql("SELECT gt_task, count(*) AS n FROM demos WHERE stage = 1 GROUP BY 1 ORDER BY 1")
    assert per_task["n"].sum() == 4 and len(per_task) == 3
    joined = store.sql("SELECT d.stage, count(*) AS frames FROM frames f JOIN demos d USING (demo_id) "
                       "GROUP BY 1 ORDER BY 1")
    lengths = store.demos_frame(["stage", "length"]).groupby("stage")["length"].sum()
    assert joined["frames"].tolist() == lengths.tolist()
    m = store.demo_ids(stage=0)[:2] + store.demo_ids(stage=1)[:3]  # a run's M, named by its ids
    cte = store.sql(f"WITH m AS (SELECT * FROM demos WHERE demo_id IN ({', '.join(repr(d) for d in m)})) "
                    "SELECT stage, count(*) AS n FROM m GROUP BY stage ORDER BY stage")
    assert cte["n"].tolist() == [2, 3]
    vectors = store.sql("SELECT demo_id, scene_key, len(scene_key) AS w FROM demos ORDER BY demo_id LIMIT 2")
    assert vectors["w"].tolist() == [DV, DV]
    np.testing.assert_array_equal(
        np.stack(vectors["scene_key"]), np.stack(store.demos_frame(["demo_id", "scene_key"])["scene_key"][:2]))
    assert store.sql("FROM frames SELECT count(*) AS n")["n"][0] == store.stats()["frames"]
    assert store.sql("SELECT COLUMNS('stage') FROM demos")["stage"].notna().all()
    assert store.sql("SELECT * FROM range(3)").shape == (3, 1)


@pytest.mark.parametrize(
    "query, message",
    [
        ("INSERT INTO demos SELECT * FROM demos", "INSERT"),
        ("UPDATE demos SET stage = 0", "UPDATE"),
        ("DELETE FROM frames", "DELETE"),
        ("CREATE TABLE x AS SELECT 1", "CREATE"),
        ("DROP TABLE demos", "DROP"),
        ("ALTER TABLE demos ADD COLUMN x INT", "ALTER"),
        ("COPY demos TO '/tmp/leak.csv'", "COPY"),
        ("COPY (SELECT * FROM demos) TO '/tmp/leak.parquet' (FORMAT parquet)", "COPY"),
        ("EXPORT DATABASE '/tmp/leak'", "EXPORT"),
        ("ATTACH '/tmp/other.db' AS other", "ATTACH"),
        ("INSTALL httpfs", "SELECT"),
        ("LOAD httpfs", "LOAD"),
        ("PRAGMA show_tables", "PRAGMA"),
        ("SET threads = 1", "SET"),
        ("CALL pragma_version()", "CALL"),
        ("SELECT 1; DROP TABLE demos", "one SQL statement"),
        ("SELECT * FROM read_csv('/etc/passwd')", "read_csv"),
        ("SELECT * FROM read_parquet('x.parquet')", "read_parquet"),
        ("SELECT * FROM '/etc/passwd'", "unknown table"),
        ("SELECT * FROM (SELECT * FROM read_json('x')) t", "read_json"),
        ("SELECT (SELECT count(*) FROM glob('/*'))", "glob"),
        ("SELECT getenv('HOME')", "getenv"),
        ("SELECT * FROM other_db.main.demos", "qualified"),
        ("SELECT * FROM query('SELECT 1')", "query"),
        ("SELECT * FROM secrets", "unknown table"),
    ],
)
def test_modifying_or_file_touching_sql_is_refused(store, query, message):
    before = store.stats()
    with pytest.raises(ReadOnlyViolation, match=message):
        store.sql(query)
    after = store.stats()
    assert after == before


def test_unparseable_and_empty_sql():
    with pytest.raises(ValidationError, match="parse"):
        check_read_only("SELEKT nothing")
    with pytest.raises(ValidationError, match="empty"):
        check_read_only("   ")


@pytest.mark.parametrize("query, message", [
    ("SELECT nonexistent_col FROM demos", "nonexistent_col"),
    ("SELECT CAST('x' AS INTEGER) FROM demos", "Conversion Error"),
])
def test_sql_that_parses_but_fails_to_run_is_one_line(store, query, message, capsys):
    with pytest.raises(SqlError, match=message):
        store.sql(query)
    assert lifelong(["memory", "sql", query, "--store", store.uri]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and message in err and "Traceback" not in err


def test_sql_cli_prints_and_writes(store, tmp_path, capsys):
    csv, parquet = tmp_path / "out.csv", tmp_path / "out.parquet"
    query = "SELECT demo_id, stage, scene_key FROM demos ORDER BY demo_id"
    assert store_cli(["memory", "sql", query, "--store", store.uri, "--csv", str(csv), "--parquet", str(parquet)]) == 0
    printed = capsys.readouterr().out
    assert "demo_id" in printed and f"({DV})]" in printed  # vectors shown shortened
    table = pq.read_table(parquet)
    assert table.num_rows == 8 and table.column_names == ["demo_id", "stage", "scene_key"]
    frame = pd.read_csv(csv)
    assert len(frame) == 8 and len(json.loads(frame["scene_key"][0])) == DV
    assert store_cli(["memory", "sql", "DELETE FROM demos", "--store", store.uri]) == 2
    assert "read-only" in capsys.readouterr().err


def test_stats_cli(store, capsys):
    assert store_cli(["memory", "stats", "--store", store.uri]) == 0
    text = capsys.readouterr().out
    assert "demos 8" in text and "stage 1: 4 demos" in text and "img-test" in text and " in M" not in text
    assert store_cli(["memory", "stats", "--store", store.uri, "--json"]) == 0
    stats = json.loads(capsys.readouterr().out)
    assert stats["demos_per_stage"] == {"0": 4, "1": 4} and "memory" not in stats


def test_stats_cli_missing_store(tmp_path, capsys):
    assert store_cli(["memory", "stats", "--store", str(tmp_path / "absent")]) == 2
    assert "no memory store" in capsys.readouterr().err
