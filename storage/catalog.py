"""The DuckDB catalog of the lake: versioned migrations, indexing from the files, read-only SQL.

The catalog file (``<lake>/catalog.duckdb``) is derived data: :meth:`Catalog.index` fills it from
the MCAP files' summaries and metadata records alone (:mod:`storage.facts`), so it can be deleted and
rebuilt at any time (``neurogaze lake index --rebuild``).

DuckDB lets one process hold a file for writing and then refuses every other process, readers
included ("Could not set lock on file"; several read-only processes may share it).  Hence: one
*catalog owner* (``neurogaze lake serve``, :mod:`services.catalog`; clients: :mod:`storage.owner`) opens it read-write and answers
SQL and index requests over Zenoh; without an owner, a command opens it itself, read-only for
queries.  A second writer gets :class:`CatalogLocked`, naming the process that holds the file.

Queries from users are read-only twice over: :func:`check_read_only` accepts exactly one ``SELECT``
(or ``EXPLAIN``) statement, as DuckDB's own parser classifies it, and the statement then runs inside
``BEGIN TRANSACTION READ ONLY``, where DuckDB refuses any write.  Parameters are bound by DuckDB
(``?`` or ``$1``), never formatted into the SQL.

Migrations are the files ``storage/migrations/NNNN_name.sql``, applied in order in one transaction
each and recorded with their SHA-256 in ``schema_migrations``; a catalog whose applied migrations
differ from the files, or that is newer than this code, is refused with a message saying so.
"""

from __future__ import annotations

import base64
import contextlib
import csv
import datetime as dt
import decimal
import hashlib
import io
import json
import math
import re
import threading
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import duckdb
import numpy as np

from shared.metrics import AXES
from storage.facts import RecordingFacts, recording_facts
from storage.lake import Lake, LakeError
from storage.mcap_reader import FileSummary, ReadError, read_summary

__all__ = [
    "CatalogError",
    "CatalogLocked",
    "ReadOnlyError",
    "Migration",
    "QueryResult",
    "IndexReport",
    "Catalog",
    "migrations",
    "check_read_only",
    "json_value",
    "window_evaluation_rows",
]

_PATH_TABLES = ("recordings", "streams", "phases", "trials", "evaluations", "window_evaluations")
_MIGRATION_NAME = re.compile(r"^(\d{4})_([a-z0-9_]+)\.sql$")


class CatalogError(LakeError):
    """The catalog cannot do what was asked (missing, wrong version, bad SQL), said in one line."""


class CatalogLocked(CatalogError):
    """Another process holds the catalog file (DuckDB's lock); reach it through the catalog owner."""


class ReadOnlyError(CatalogError):
    """A statement that would write, sent where only reading is allowed."""


@dataclass(frozen=True)
class Migration:
    """One versioned schema change."""

    version: int
    name: str
    sql: str

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.sql.encode()).hexdigest()


def migrations() -> list[Migration]:
    """The migrations shipped with this code, in version order."""
    found = []
    for entry in resources.files("storage.migrations").iterdir():
        match = _MIGRATION_NAME.match(entry.name)
        if match:
            found.append(Migration(int(match.group(1)), match.group(2), entry.read_text(encoding="utf-8")))
    found.sort(key=lambda m: m.version)
    versions = [m.version for m in found]
    if versions != list(range(1, len(found) + 1)):
        raise CatalogError(f"catalog migrations must be numbered 1, 2, 3, ... without gaps; found {versions}")
    return found


def check_read_only(sql: str) -> None:
    """Refuse anything but one read-only statement (``SELECT``, ``WITH ... SELECT``, ``EXPLAIN``).

    Raises
    ------
    ReadOnlyError
        For a statement that could write (INSERT, COPY, ATTACH, SET, PRAGMA, ...) or several statements.
    CatalogError
        If the SQL does not parse.
    """
    try:
        statements = duckdb.extract_statements(sql)
    except duckdb.Error as exc:
        raise CatalogError(f"the SQL does not parse: {str(exc).splitlines()[0]}") from None
    if len(statements) != 1:
        raise ReadOnlyError(f"expected exactly one SELECT statement, got {len(statements)} statements")
    kind = statements[0].type
    allowed = (duckdb.StatementType.SELECT, duckdb.StatementType.EXPLAIN)
    if kind not in allowed:
        name = str(kind).rsplit(".", 1)[-1]
        raise ReadOnlyError(f"the catalog is read-only here: expected a SELECT statement, got {name}")
    if kind == duckdb.StatementType.EXPLAIN:
        # EXPLAIN ANALYZE runs its statement: what is explained must itself be read-only.
        inner = re.sub(r"^\s*EXPLAIN\s+(ANALYZE\s+)?", "", statements[0].query, flags=re.IGNORECASE)
        if inner == statements[0].query or not inner.strip():
            raise ReadOnlyError("the catalog is read-only here: cannot tell what this EXPLAIN explains")
        check_read_only(inner)


def json_value(value: Any) -> Any:
    """A DuckDB result value as JSON: times as ISO-8601, decimals as floats, NaN as null, bytes as base64."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return None if math.isnan(value) or math.isinf(value) else value
    if isinstance(value, (dt.datetime, dt.date, dt.time)):
        return value.isoformat()
    if isinstance(value, dt.timedelta):
        return value.total_seconds()
    if isinstance(value, decimal.Decimal):
        return float(value)
    if isinstance(value, uuid.UUID):
        return str(value)
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode()
    if isinstance(value, dict):
        return {str(k): json_value(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_value(v) for v in value]
    return str(value)


@dataclass
class QueryResult:
    """Columns, their DuckDB types and the rows of a query (values converted by :func:`json_value`)."""

    columns: list[str]
    types: list[str]
    rows: list[list[Any]]
    truncated: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"columns": self.columns, "types": self.types, "rows": self.rows, "truncated": self.truncated}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> QueryResult:
        return cls(list(data["columns"]), list(data["types"]), [list(r) for r in data["rows"]],
                   bool(data.get("truncated", False)))

    def records(self) -> list[dict[str, Any]]:
        """Rows as dicts keyed by column."""
        return [dict(zip(self.columns, row)) for row in self.rows]

    def format(self, fmt: str = "table") -> str:
        """The result as ``table`` (aligned text), ``csv`` or ``json`` (one array of objects)."""
        if fmt == "json":
            return json.dumps(self.records(), indent=None) + "\n"
        if fmt == "csv":
            out = io.StringIO()
            writer = csv.writer(out, lineterminator="\n")
            writer.writerow(self.columns)
            for row in self.rows:
                writer.writerow(["" if v is None else (json.dumps(v) if isinstance(v, (list, dict)) else v)
                                 for v in row])
            return out.getvalue()
        if fmt != "table":
            raise CatalogError(f"output format must be table, csv or json, got {fmt!r}")
        cells = [[_cell(v) for v in row] for row in self.rows]
        widths = [max([len(c)] + [len(r[i]) for r in cells]) for i, c in enumerate(self.columns)]
        lines = ["  ".join(c.ljust(w) for c, w in zip(self.columns, widths)).rstrip(),
                 "  ".join("-" * w for w in widths)]
        lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in cells]
        tail = f"({len(self.rows)} row{'s' if len(self.rows) != 1 else ''}{', truncated' if self.truncated else ''})"
        return "\n".join(lines + [tail]) + "\n"


def _cell(value: Any) -> str:
    if value is None:
        return "NULL"
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return str(value)


@dataclass
class IndexReport:
    """What :meth:`Catalog.index` did."""

    indexed: int = 0
    unchanged: int = 0
    removed: int = 0
    sessions: int = 0
    partial: list[str] = field(default_factory=list)
    errors: list[list[str]] = field(default_factory=list)
    seconds: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _number(value: str | None, kind: type) -> Any:
    try:
        return kind(value) if value not in (None, "") else None
    except ValueError:
        return None


def window_evaluation_rows(summary: FileSummary, relative_path: str, session_id: str) -> list[dict[str, Any]]:
    """Rows of ``window_evaluations`` (migration 0004) from a file's ``window_evaluation`` records
    (:func:`storage.recorder.window_evaluation_records`): one per window and axis; a record missing
    its window or times is skipped, a repeated one kept once."""
    rows: dict[tuple[Any, ...], dict[str, Any]] = {}
    for r in summary.records("window_evaluation"):
        window, start, end = _number(r.get("window"), int), _number(r.get("start_s"), float), _number(r.get("end_s"), float)
        if window is None or start is None or end is None:
            continue
        phase, trial, version = r.get("phase", ""), _number(r.get("trial"), int) or 0, r.get("model_version", "")
        for axis in AXES:
            rows[(phase, trial, version, window, axis)] = {
                "path": relative_path, "session_id": session_id, "phase": phase, "trial": trial,
                "model_version": version, "window_index": window, "start_s": start, "end_s": end,
                "samples": _number(r.get("samples"), int) or 0, "axis": axis,
                "rmse_m": _number(r.get(f"rmse_m_{axis}"), float),
            }
    return list(rows.values())


def _cast(column: str, sql_type: str) -> str:
    q = f'"{column}"'
    if sql_type.startswith("TIMESTAMP"):
        return f"make_timestamptz(CAST({q} AS BIGINT) // 1000) AS {q}"  # ns -> us
    return f"CAST({q} AS {sql_type}) AS {q}"


class Catalog:
    """A connection to the catalog file.

    Parameters
    ----------
    path
        The DuckDB file (created, with the schema, when opened for writing).
    read_only
        Open for reading only (several processes may); the file must exist and be up to date.
    external_access
        False forbids queries to touch files or the network (``read_csv``, ``COPY``...): the
        catalog owner opens it so, since it runs SQL sent by other hosts.

    Raises
    ------
    CatalogLocked
        If another process holds the file.
    CatalogError
        If the file is missing (read-only), not a DuckDB file, or of another schema version.
    """

    def __init__(self, path: str | Path, *, read_only: bool = False, external_access: bool = True) -> None:
        self.path = Path(path)
        self.read_only = read_only
        self._lock = threading.RLock()
        self._types: dict[str, dict[str, str]] = {}
        if read_only and not self.path.is_file():
            raise CatalogError(f"no catalog at {self.path}: run `neurogaze lake index` to build it from the files")
        if not read_only:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CatalogError(f"cannot create {self.path.parent}: {exc.strerror}") from None
        try:
            self._con = duckdb.connect(str(self.path), read_only=read_only)
        except duckdb.IOException as exc:
            text = str(exc)
            if "lock" in text.lower():
                holder = re.search(r"PID (\d+)", text)
                who = f" (process {holder.group(1)})" if holder else ""
                raise CatalogLocked(
                    f"the catalog {self.path} is held by another process{who}; query it through the "
                    f"catalog owner (`neurogaze lake serve`) or stop that process"
                ) from None
            raise CatalogError(f"cannot open the catalog {self.path}: {text.splitlines()[0]}") from None
        except duckdb.Error as exc:
            raise CatalogError(f"cannot open the catalog {self.path}: {str(exc).splitlines()[0]}") from None
        try:
            if read_only:
                self._check_version()
            else:
                self.migrate()
            if not external_access:
                # Queries from other hosts must not read this host's files (read_csv('/etc/...')).
                self._con.execute("SET enable_external_access = false")
        except BaseException:
            self._con.close()
            raise

    # --- life cycle ---------------------------------------------------------------------------------

    def close(self) -> None:
        with self._lock:
            self._con.close()

    def __enter__(self) -> Catalog:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # --- migrations ---------------------------------------------------------------------------------

    def _applied(self) -> dict[int, str]:
        exists = self._con.execute(
            "SELECT count(*) FROM information_schema.tables WHERE table_name = 'schema_migrations'"
        ).fetchone()[0]
        if not exists:
            return {}
        return dict(self._con.execute("SELECT version, sha256 FROM schema_migrations").fetchall())

    def _check_applied(self, applied: dict[int, str], known: list[Migration]) -> None:
        by_version = {m.version: m for m in known}
        for version, sha in sorted(applied.items()):
            mine = by_version.get(version)
            if mine is None:
                raise CatalogError(
                    f"the catalog {self.path} has schema version {max(applied)}, newer than this neurogaze "
                    f"knows ({len(known)}); upgrade neurogaze or rebuild the catalog"
                )
            if mine.sha256 != sha:
                raise CatalogError(
                    f"migration {version:04d}_{mine.name} differs from the one applied to {self.path}; "
                    f"delete the catalog and run `neurogaze lake index` (the files are the source of truth)"
                )

    def _check_version(self) -> None:
        known = migrations()
        applied = self._applied()
        self._check_applied(applied, known)
        if len(applied) < len(known):
            raise CatalogError(
                f"the catalog {self.path} has schema version {len(applied)}; this neurogaze needs "
                f"{len(known)}: run `neurogaze lake index` once to migrate it"
            )

    def migrate(self) -> list[int]:
        """Apply the migrations not yet applied; returns their versions."""
        with self._lock:
            con = self._con
            con.execute(
                "CREATE TABLE IF NOT EXISTS schema_migrations (version INTEGER PRIMARY KEY, name VARCHAR NOT NULL, "
                "sha256 VARCHAR NOT NULL, applied_at TIMESTAMPTZ NOT NULL)"
            )
            known = migrations()
            applied = self._applied()
            self._check_applied(applied, known)
            done = []
            for migration in known:
                if migration.version in applied:
                    continue
                con.execute("BEGIN TRANSACTION")
                try:
                    con.execute(migration.sql)
                    con.execute("INSERT INTO schema_migrations VALUES (?, ?, ?, now())",
                                [migration.version, migration.name, migration.sha256])
                    con.execute("COMMIT")
                except duckdb.Error as exc:
                    con.execute("ROLLBACK")
                    raise CatalogError(
                        f"migration {migration.version:04d}_{migration.name} failed: {str(exc).splitlines()[0]}"
                    ) from None
                done.append(migration.version)
            return done

    @property
    def schema_version(self) -> int:
        """The highest applied migration."""
        with self._lock:
            applied = self._applied()
        return max(applied) if applied else 0

    # --- queries ------------------------------------------------------------------------------------

    def query(self, sql: str, params: Sequence[Any] | dict[str, Any] | None = None, *,
              max_rows: int | None = None) -> QueryResult:
        """Run one read-only statement with bound ``params``; returns at most ``max_rows`` rows.

        Raises
        ------
        ReadOnlyError
            For anything but one SELECT/EXPLAIN statement, or a statement that tries to write.
        CatalogError
            For SQL that fails (unknown table, wrong parameter count, ...), with DuckDB's message.
        """
        check_read_only(sql)
        with self._lock:
            cursor = self._con.cursor()
        try:
            if not self.read_only:
                cursor.execute("BEGIN TRANSACTION READ ONLY")
            try:
                result = cursor.execute(sql, params if params is not None else None)
                description = result.description or []
                rows = result.fetchmany(max_rows + 1) if max_rows is not None else result.fetchall()
            except duckdb.TransactionException as exc:
                raise ReadOnlyError(f"the catalog is read-only here: {str(exc).splitlines()[0]}") from None
            except (duckdb.Error, TypeError, ValueError) as exc:
                raise CatalogError(f"query failed: {str(exc).splitlines()[0]}") from None
            finally:
                if not self.read_only:
                    try:
                        cursor.execute("ROLLBACK")
                    except duckdb.Error:
                        pass
        finally:
            cursor.close()
        truncated = max_rows is not None and len(rows) > max_rows
        rows = rows[:max_rows] if truncated else rows
        return QueryResult(
            columns=[d[0] for d in description],
            types=[str(d[1]) for d in description],
            rows=[[json_value(v) for v in row] for row in rows],
            truncated=truncated,
        )

    # --- indexing -----------------------------------------------------------------------------------

    def _require_writable(self) -> None:
        if self.read_only:
            raise ReadOnlyError(f"the catalog {self.path} is open read-only; indexing needs the writer")

    def _column_types(self, table: str) -> dict[str, str]:
        types = self._types.get(table)
        if types is None:
            rows = self._con.execute(
                "SELECT column_name, data_type FROM information_schema.columns WHERE table_name = ? "
                "ORDER BY ordinal_position", [table]).fetchall()
            types = self._types[table] = dict(rows)
        return types

    def _insert(self, table: str, rows: list[dict[str, Any]], *, or_ignore: bool = False) -> None:
        if not rows:
            return
        types = {c: t for c, t in self._column_types(table).items() if c in rows[0]}
        # DuckDB scans a dict of numpy arrays in one statement: orders of magnitude faster than
        # executemany (20,000 rows: 7 ms instead of 10 s here).
        frame = {c: np.array([r.get(c) for r in rows], dtype=object) for c in types}
        select = ", ".join(_cast(c, t) for c, t in types.items())
        with self._registered("ng_rows", frame):
            self._con.execute(f"INSERT {'OR IGNORE ' if or_ignore else ''}INTO {table} BY NAME SELECT {select} FROM ng_rows")

    @contextlib.contextmanager
    def _registered(self, name: str, columns: dict[str, np.ndarray]) -> Iterator[None]:
        # A registered view rather than a replacement scan: it works with external access disabled.
        self._con.register(name, columns)
        try:
            yield
        finally:
            self._con.unregister(name)

    def index(self, lake: Lake, paths: Iterable[str | Path] | None = None, *, rebuild: bool = False) -> IndexReport:
        """Bring the catalog up to date with the lake's files.

        Parameters
        ----------
        lake
            The lake whose files are indexed (paths are stored relative to its root).
        paths
            Index only these finished files (what the recorder asks for after each session); None:
            every finished file of the lake, dropping rows of files that are gone.
        rebuild
            Empty every table first and index every file (``lake index --rebuild``).

        Returns
        -------
        IndexReport
            Counts, the unfinished ``.part`` files seen (to recover), and per-file errors.
        """
        self._require_writable()
        started = time.perf_counter()
        report = IndexReport()
        whole_lake = paths is None
        files = list(lake.files()) if whole_lake else [Path(p).absolute() for p in paths]
        if whole_lake:
            report.partial = [str(p) for p in lake.files(partial=True)]
        with self._lock:
            con = self._con
            known = {row[0]: (row[1], row[2]) for row in
                     con.execute("SELECT path, file_size, file_mtime_ns FROM recordings").fetchall()}
            todo: list[tuple[str, Path]] = []
            present = set()
            for file in files:
                rel = lake.relative(file)
                present.add(rel)
                try:
                    stat = file.stat()
                except OSError as exc:
                    report.errors.append([rel, f"cannot stat: {exc.strerror}"])
                    continue
                if not rebuild and known.get(rel) == (stat.st_size, stat.st_mtime_ns):
                    report.unchanged += 1
                else:
                    todo.append((rel, file))
            removed = sorted(set(known) - present) if whole_lake else []
            facts: list[RecordingFacts] = []
            windows: list[dict[str, Any]] = []
            for rel, file in todo:
                try:
                    summary = read_summary(file)
                    found = recording_facts(summary, rel)
                except (ReadError, ValueError) as exc:
                    report.errors.append([rel, str(exc)])
                    continue
                facts.append(found)
                windows.extend(window_evaluation_rows(summary, rel, found.session_id))
            replaced = [f.path for f in facts] + removed
            affected = {f.session_id for f in facts}
            con.execute("BEGIN TRANSACTION")
            try:
                if rebuild:
                    for table in _PATH_TABLES + ("models", "sessions", "subjects"):
                        con.execute(f"DELETE FROM {table}")
                elif replaced:
                    with self._registered("ng_gone", {"path": np.array(replaced, dtype=object)}):
                        affected |= {r[0] for r in con.execute(
                            "SELECT DISTINCT session_id FROM recordings WHERE path IN (SELECT path FROM ng_gone)").fetchall()}
                        for table in _PATH_TABLES:
                            con.execute(f"DELETE FROM {table} WHERE path IN (SELECT path FROM ng_gone)")
                rows: dict[str, list[dict[str, Any]]] = {}
                for f in facts:
                    for table, table_rows in f.tables().items():
                        rows.setdefault(table, []).extend(table_rows)
                now_ns = time.time_ns()
                for r in rows.get("recordings", []):
                    r["indexed_at"] = now_ns
                rows["window_evaluations"] = windows
                for table in _PATH_TABLES:
                    self._insert(table, rows.get(table, []))
                self._insert("models", rows.get("models", []), or_ignore=True)
                self._refresh_sessions(None if rebuild else affected)
                con.execute("COMMIT")
            except BaseException:
                con.execute("ROLLBACK")
                raise
        report.indexed = len(facts)
        report.removed = len(removed)
        report.sessions = len(affected)
        report.seconds = time.perf_counter() - started
        return report

    def _refresh_sessions(self, affected: set[str] | None) -> None:
        if affected is not None and not affected:
            return
        ids = {"session_id": np.array(sorted(affected or ()), dtype=object)}
        with self._registered("ng_ids", ids):
            self._aggregate_sessions(affected is not None)

    def _aggregate_sessions(self, only_affected: bool) -> None:
        con = self._con
        where = ""
        if only_affected:
            con.execute("DELETE FROM sessions WHERE session_id IN (SELECT session_id FROM ng_ids)")
            where = "WHERE r.session_id IN (SELECT session_id FROM ng_ids)"
        con.execute(f"""
            INSERT INTO sessions
            SELECT r.session_id,
                   coalesce(max(r.subject) FILTER (WHERE r.subject <> ''), ''),
                   coalesce(max(r.experiment) FILTER (WHERE r.experiment <> ''), ''),
                   coalesce(max(r.site) FILTER (WHERE r.site <> ''), ''),
                   min(r.started_at),
                   max(r.ended_at),
                   (max(r.end_ns) - min(r.start_ns)) / 1e9,
                   count(*),
                   sum(r.messages),
                   sum(r.bytes),
                   coalesce(sum(g.lost), 0),
                   bool_or(r.recovered),
                   max(r.software_version),
                   max(r.arm)
            FROM recordings r
            LEFT JOIN (SELECT path, sum(lost) AS lost FROM streams GROUP BY path) g USING (path)
            {where}
            GROUP BY r.session_id
        """)
        con.execute("DELETE FROM subjects")
        con.execute("""
            INSERT INTO subjects
            SELECT subject, count(*),
                   coalesce(list(DISTINCT experiment ORDER BY experiment) FILTER (WHERE experiment <> ''), []),
                   min(started_at), max(started_at)
            FROM sessions WHERE subject <> '' GROUP BY subject
        """)
