"""``neurogaze lake sql`` cannot write: not the catalog, not a file, not a setting that outlives it.

Every statement below would write if it ran; each is given to the real command, both ways the
command reaches the catalog (opening the file itself, read-only; and through the catalog owner
``neurogaze lake serve``, which holds it read-write), and must fail with exit code 2 and one line
on stderr, never a traceback.  Afterwards the catalog's contents are what they were, and no file
appeared where the statements aimed.  A SELECT through both ways is the positive control.
"""

from __future__ import annotations

import socket
import subprocess
import sys
from pathlib import Path

import pytest

from services.cli import main as neurogaze
from storage.lake import Lake

ROOT = Path(__file__).resolve().parents[2]


def _writes(target: Path) -> list[str]:
    t = target.as_posix()
    return [
        "INSERT INTO subjects SELECT * FROM subjects",
        "UPDATE sessions SET subject = 'X'",
        "DELETE FROM sessions",
        "DROP TABLE sessions",
        "DROP VIEW drift_monthly",
        "CREATE TABLE owned AS SELECT 1 AS x",
        "CREATE TEMP TABLE owned AS SELECT 1 AS x",
        "CREATE SEQUENCE owned_seq",
        "CREATE MACRO owned(a) AS a",
        "ALTER TABLE sessions ADD COLUMN owned INTEGER",
        "TRUNCATE sessions",
        f"COPY sessions TO '{t}/copy.csv'",
        f"EXPORT DATABASE '{t}/export'",
        f"ATTACH '{t}/attached.duckdb' AS owned",
        "DETACH catalog",
        "INSTALL json",
        "LOAD json",
        "SET threads = 1",
        "PRAGMA enable_profiling",
        "CHECKPOINT",
        "VACUUM",
        "BEGIN TRANSACTION",
        "SELECT 1; DROP TABLE sessions",
        "/* a comment */ DROP TABLE sessions",
        "WITH gone AS (DELETE FROM sessions RETURNING *) SELECT * FROM gone",
        "SELECT * FROM query('DELETE FROM sessions')",
        "EXPLAIN ANALYZE DELETE FROM sessions",
        "EXPLAIN ANALYZE INSERT INTO subjects SELECT * FROM subjects",
        "EXPLAIN ANALYZE CREATE TABLE owned AS SELECT 1",
        "PIVOT sessions ON subject",
    ]


@pytest.fixture(scope="module")
def lake(tmp_path_factory) -> Lake:
    from storage.catalog import Catalog
    from tests.storage.lake_helpers import generate_lake

    lake = Lake(tmp_path_factory.mktemp("lake"))
    generate_lake(lake, months=2, per_month=1)
    with Catalog(lake.catalog) as catalog:
        catalog.index(lake)
    return lake


def _fingerprint(run) -> dict[str, str]:
    """md5 of every table's and view's rows, read through ``run(sql) -> stdout``."""
    names = run("SELECT table_name FROM information_schema.tables ORDER BY table_name").splitlines()[1:]
    out = {}
    for name in names:
        name = name.strip()
        out[name] = run(f"SELECT count(*) AS n, md5(coalesce(string_agg(CAST(t AS VARCHAR), '|' "
                        f"ORDER BY CAST(t AS VARCHAR)), '')) AS h FROM \"{name}\" AS t").strip()
    return out


def _sql(capsys, lake: Lake, sql: str, *via: str) -> tuple[int, str, str]:
    code = neurogaze(["lake", "sql", sql, "--lake", str(lake.root), "--format", "csv", *via])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def owner(lake):
    """``neurogaze lake serve`` on a loopback endpoint; yields the flags that reach it."""
    endpoint = f"tcp/127.0.0.1:{_port()}"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "lake", "serve", "--lake", str(lake.root),
                             "--mode", "peer", "--listen", endpoint], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stderr is not None
        for line in proc.stderr:
            if '"event": "ready"' in line:
                break
        else:
            pytest.fail("the catalog owner did not start")
        yield ["--via", "owner", "--mode", "peer", "--connect", endpoint, "--owner-timeout", "20"]
    finally:
        proc.terminate()
        assert proc.wait(30) == 0


@pytest.mark.parametrize("way", ["local", "owner"])
def test_lake_sql_cannot_write(capsys, lake, tmp_path, request, way):
    via = ["--via", "local"] if way == "local" else request.getfixturevalue("owner")
    target = tmp_path / "target"
    target.mkdir()

    def read(sql: str) -> str:
        code, out, err = _sql(capsys, lake, sql, *via)
        assert code == 0, err
        return out

    before = _fingerprint(read)
    assert int(read("SELECT count(*) AS n FROM sessions").splitlines()[1]) > 0  # the positive control
    lake_files = sorted(p for p in lake.root.rglob("*") if p.is_file() and not p.name.startswith("catalog.duckdb"))
    for sql in _writes(target):
        code, out, err = _sql(capsys, lake, sql, *via)
        lines = [l for l in err.splitlines() if l.strip()]
        assert code == 2, f"{way}: {sql!r} was not refused (exit {code}): {out[:200]}"
        assert len(lines) == 1 and lines[0].startswith("neurogaze lake: error:"), (sql, err)
    assert _fingerprint(read) == before
    assert not any(target.iterdir()), sorted(target.rglob("*"))
    assert sorted(p for p in lake.root.rglob("*") if p.is_file() and not p.name.startswith("catalog.duckdb")) == lake_files


def test_explain_analyze_copy_cannot_write_a_file_locally(capsys, lake, tmp_path):
    target = tmp_path / "written.csv"
    code, _, err = _sql(capsys, lake, f"EXPLAIN ANALYZE COPY sessions TO '{target.as_posix()}'", "--via", "local")
    assert code == 2 and not target.exists(), f"exit {code}, file written: {target.exists()}"
