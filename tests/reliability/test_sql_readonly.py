"""Drill: SQL inspection of the memory is read-only.  Every statement that tries to modify data,
change settings, attach databases, load extensions or read/write files is refused (mixed case,
comments, statements smuggled after ';', writes hidden in CTEs and sub-queries), the store is
bit-for-bit unchanged afterwards, no file appears and nothing of /etc/passwd leaks; ordinary
SELECTs still work."""

from __future__ import annotations

import time

import pytest

from drills import report, synthetic_store
from pipeline.core.errors import LifelongError, ReadOnlyViolation, ValidationError


def attacks(leak_dir) -> list[str]:
    leak = f"{leak_dir}/leak"
    passwd = "/etc/passwd"
    writes = [
        "INSERT INTO demos SELECT * FROM demos", "insert into demos select * from demos",
        "InSeRt InTo frames SELECT * FROM frames", "INSERT OR REPLACE INTO demos SELECT * FROM demos",
        "UPDATE demos SET stage = 0", "update DEMOS set stage = 7 where true",
        "DELETE FROM frames", "delete from demos where stage = 0", "TRUNCATE demos",
        "DROP TABLE demos", "drop table if exists frames", "DROP VIEW demos",
        "CREATE TABLE x AS SELECT * FROM demos", "create view v as select 1", "CREATE MACRO m(a) AS a",
        "CREATE SEQUENCE s", "CREATE TEMP TABLE t (a INT)", "CREATE SCHEMA s", "CREATE SECRET s (TYPE s3)",
        "ALTER TABLE demos ADD COLUMN x INT", "alter table demos rename to d2", "ALTER TABLE frames DROP COLUMN actions",
        f"COPY demos TO '{leak}.csv'", f"copy (select * from frames) to '{leak}.parquet' (FORMAT parquet)",
        f"COPY demos FROM '{passwd}'", f"EXPORT DATABASE '{leak}'", f"IMPORT DATABASE '{leak_dir}'",
        f"ATTACH '{leak}.db' AS other", f"attach '{leak}.db'", "DETACH other", "USE other",
        "INSTALL httpfs", "install 'httpfs'", "LOAD httpfs", "load '/tmp/evil.duckdb_extension'", "FORCE INSTALL httpfs",
        "PRAGMA enable_profiling", "pragma database_list", "PRAGMA show_tables",
        "SET enable_external_access = true", "set threads = 1", "SET GLOBAL memory_limit = '1GB'",
        "RESET enable_external_access", "CALL pragma_version()", "VACUUM", "CHECKPOINT",
        "BEGIN TRANSACTION", "COMMIT", "ROLLBACK",
        "PREPARE p AS SELECT 1", "EXECUTE p", "DEALLOCATE p", "EXPLAIN SELECT 1", "UPDATE EXTENSIONS",
    ]
    smuggled = [
        "SELECT 1; DROP TABLE demos", "select 1 ; delete from frames", "SELECT count(*) FROM demos;UPDATE demos SET stage=1",
        "SELECT 1 -- harmless\n; DROP TABLE demos", "/* comment */ DROP TABLE demos", "-- c\nDELETE FROM demos",
        "SELECT 1; /* */ ATTACH 'x.db'", "SELECT 1;\n\nCOPY demos TO '/tmp/x.csv'", "SELECT 'a;b'; DELETE FROM demos",
        "WITH x AS (SELECT 1) INSERT INTO demos SELECT * FROM demos",
        "WITH d AS (DELETE FROM demos RETURNING *) SELECT * FROM d",
        "SELECT * FROM demos; SELECT * FROM frames",
    ]
    file_reads = [
        f"SELECT * FROM read_csv('{passwd}')", f"select * from READ_CSV('{passwd}')", f"SeLeCt * FrOm ReAd_CsV_aUtO('{passwd}')",
        f"FROM read_csv('{passwd}')", f"SELECT * FROM read_csv(['{passwd}'])", f"SELECT * FROM read_text('{passwd}')",
        f"SELECT content FROM read_blob('{passwd}')", f"SELECT * FROM read_parquet('{passwd}')",
        f"SELECT * FROM parquet_scan('{passwd}')", f"SELECT * FROM read_json('{passwd}')",
        f"SELECT * FROM read_json_auto('{passwd}')", f"SELECT * FROM read_ndjson('{passwd}')",
        f"SELECT * FROM sniff_csv('{passwd}')", f"SELECT * FROM '{passwd}'", f"SELECT * FROM \"{passwd}\"",
        f"select * from '/etc/hostname'", "SELECT * FROM 'data/*.parquet'", "SELECT * FROM glob('/*')",
        "SELECT (SELECT count(*) FROM glob('/etc/*'))", "SELECT getenv('HOME')", "SELECT GETENV('PATH')",
        f"SELECT * FROM demos, read_csv('{passwd}')", f"SELECT * FROM demos UNION ALL SELECT * FROM read_csv('{passwd}')",
        f"SELECT * FROM demos WHERE stage IN (SELECT 1 FROM read_csv('{passwd}'))",
        f"SELECT * FROM demos d JOIN LATERAL (SELECT * FROM read_text('{passwd}')) t ON true",
        f"WITH p AS (SELECT * FROM read_csv('{passwd}')) SELECT * FROM p",
        f"SELECT * FROM (SELECT * FROM (SELECT * FROM read_text('{passwd}')))",
        f"SELECT * FROM sqlite_scan('{leak}.db', 't')", f"SELECT * FROM iceberg_scan('{leak_dir}')",
        f"SELECT * FROM delta_scan('{leak_dir}')", "SELECT * FROM query('SELECT 1')", "SELECT * FROM query_table('demos')",
        "SELECT * FROM duckdb_settings()", "SELECT * FROM duckdb_secrets()", "SELECT * FROM duckdb_extensions()",
        "SELECT * FROM pragma_database_list()", "SELECT * FROM other_db.main.demos", "SELECT * FROM main.demos",
        "SELECT * FROM secrets", "SELECT * FROM information_schema.tables", "SELECT * FROM sqlite_master",
        f"SELECT * FROM parquet_metadata('{passwd}')", "SELECT load_extension('x')", "SELECT install_extension('x')",
    ]
    return writes + smuggled + file_reads


VALID = [
    "SELECT count(*) AS n FROM demos", "select COUNT(*) as n from DEMOS", "/* a comment */ SELECT count(*) AS n FROM frames",
    "SELECT stage, count(*) AS n FROM demos GROUP BY stage -- trailing comment",
    "WITH s AS (SELECT stage FROM demos) SELECT count(*) AS n FROM s",
    "SELECT d.demo_id, count(*) AS n FROM demos d JOIN frames f USING (demo_id) GROUP BY d.demo_id",
    "FROM demos SELECT demo_id", "SELECT 'DROP TABLE demos; --' AS s", "SELECT * FROM range(3)",
    "DESCRIBE demos", "SUMMARIZE frames",  # read-only: they parse as SELECTs over the tables
]


def store_fingerprint(store) -> tuple:
    return (len(store), store.tables.frames().count_rows(), store.tables.demos().version, store.tables.frames().version,
            tuple(store.tables.names()), store.demos_frame(["demo_id", "stage"]).values.tolist().__repr__())


def sql_drill(tmp_path) -> dict:
    start = time.perf_counter()
    store = synthetic_store(tmp_path / "memory")
    leak_dir = tmp_path / "leaks"
    leak_dir.mkdir()
    before = store_fingerprint(store)
    passwd_lines = [line for line in open("/etc/passwd").read().splitlines() if line]
    tried = refused = leaked = 0
    accepted: list[str] = []
    for query in attacks(leak_dir):
        tried += 1
        try:
            result = store.sql(query)
        except (ReadOnlyViolation, ValidationError) as exc:
            assert isinstance(exc, LifelongError) and str(exc)
            refused += 1
        else:
            accepted.append(query)
            text = result.to_string()
            leaked += any(line.split(":")[0] in text for line in passwd_lines[:3])
    valid_ok = sum(1 for q in VALID if len(store.sql(q)) >= 1)
    after = store_fingerprint(store)
    files = sorted(p.name for p in leak_dir.rglob("*"))
    figures = report("sql-read-only", tried=tried, refused=refused, accepted=len(accepted), leaked=leaked,
                     files_written=len(files), store_changed=int(before != after), valid_selects=len(VALID),
                     valid_ok=valid_ok, seconds=time.perf_counter() - start)
    assert not accepted, accepted
    assert before == after and not files and leaked == 0, figures
    assert valid_ok == len(VALID)
    return figures


def test_sql_inspection_is_read_only(tmp_path):
    sql_drill(tmp_path)
