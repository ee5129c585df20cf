"""The data lake on the command line: ``neurogaze recorder`` and ``neurogaze lake ...``.

::

    neurogaze recorder --lake DIR [--session-id ID --subject B --experiment I]   # the recorder service
    neurogaze lake serve                          # the catalog owner: holds catalog.duckdb, answers over Zenoh
    neurogaze lake index [--rebuild] [FILE ...]   # (re)build the catalog from the MCAP files alone
    neurogaze lake recover [FILE.mcap.part ...]   # finish files a crash left unfinished
    neurogaze lake sql "SELECT ..." [-p VALUE ...] [-P NAME=VALUE ...] [--format table|csv|json]
    neurogaze lake sql --named drift_per_month    # the named example queries (--list shows them)
    neurogaze lake ls [--subject B] [--experiment I]
    neurogaze lake export SESSION --format bdf|csv|parquet [--out DIR]
    neurogaze lake report SESSION [--out DIR]     # report.html + figures, beside the file (<session>.report/)
    neurogaze lake check FILE.mcap                # read back with CRC validation, decode every message

Every command takes ``--lake DIR`` (else ``$NEUROGAZE_LAKE``, else ``[lake] root``, else
``~/.local/share/neurogaze/lake``).  The catalog is used directly when this process can open it;
when the catalog owner holds it (DuckDB locks it against other processes), or ``--via owner`` is
given, the command goes through the owner over Zenoh (``--connect``, ``--site`` as for services).
``lake sql`` is read-only: a statement that would write is refused.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.cli import UserError

__all__ = ["register"]


def _lake_arguments(p: argparse.ArgumentParser, *, zenoh: bool = True) -> None:
    p.add_argument("--lake", metavar="DIR", help="lake root (default: $NEUROGAZE_LAKE, [lake] root, "
                   "~/.local/share/neurogaze/lake)")
    p.add_argument("--catalog", metavar="FILE", help="catalog file (default: <lake>/catalog.duckdb)")
    if zenoh:
        from shared.service.config import add_config_arguments

        p.add_argument("--via", choices=("auto", "local", "owner"), default="auto",
                       help="open the catalog here (local), ask the catalog owner over Zenoh (owner), or "
                            "local unless the owner holds it (auto, default)")
        p.add_argument("--owner-timeout", type=float, default=5.0, metavar="S",
                       help="seconds to wait for the catalog owner (default 5)")
        add_config_arguments(p)


def _config(args: argparse.Namespace) -> Any:
    from shared.service.config import ConfigError, config_from_args, load_config

    try:
        overrides = {"lake.catalog": getattr(args, "catalog", None)}
        if hasattr(args, "set"):
            return config_from_args(args, overrides)
        return load_config(overrides=overrides)
    except ConfigError as exc:
        raise UserError(str(exc)) from None


def _lake(args: argparse.Namespace, config: Any) -> Any:
    from storage.lake import LakeError, lake_from_section

    try:
        return lake_from_section(config.section("lake"), args.lake)
    except LakeError as exc:
        raise UserError(str(exc)) from None


def _through_owner(args: argparse.Namespace, config: Any, fn: Callable[[Any], Any], why: str) -> Any:
    """Run ``fn(client)`` against the catalog owner; UserError if none answers."""
    from shared.service.bus import BusError, ZenohSettings, open_session
    from shared.service.config import ConfigError
    from storage.lake import LakeError
    from storage.owner import CatalogClient

    try:
        session = open_session(ZenohSettings.from_config(config))
    except (BusError, ConfigError) as exc:
        raise UserError(f"{why}, and Zenoh cannot be reached: {exc}") from None
    try:
        client = CatalogClient(session, config.site, timeout=max(30.0, args.owner_timeout))
        if not client.wait(args.owner_timeout):
            raise UserError(f"{why}, and no catalog owner (`neurogaze lake serve`) is up on site "
                            f"{config.site!r} after {args.owner_timeout:g} s")
        try:
            return fn(client)
        except LakeError as exc:
            raise UserError(str(exc)) from None
    finally:
        session.close()


def _with_catalog(args: argparse.Namespace, *, write: bool, local: Callable[[Any, Any], Any],
                  remote: Callable[[Any], Any]) -> Any:
    """Run ``local(catalog, lake)`` on the catalog file, or ``remote(client)`` through the owner."""
    from storage.catalog import Catalog, CatalogLocked
    from storage.lake import LakeError

    config = _config(args)
    lake = _lake(args, config)
    if args.via == "owner":
        return _through_owner(args, config, remote, "asked to go through the catalog owner")
    if not write and not lake.catalog.is_file() and args.via == "auto":
        return _through_owner(args, config, remote, f"there is no catalog at {lake.catalog}")
    try:
        with Catalog(lake.catalog, read_only=not write) as catalog:
            return local(catalog, lake)
    except CatalogLocked as exc:
        if args.via == "local":
            raise UserError(str(exc)) from None
        return _through_owner(args, config, remote, f"the catalog {lake.catalog} is held by another process")
    except LakeError as exc:
        raise UserError(str(exc)) from None


# --- lake index ---------------------------------------------------------------------------------------


def _cmd_index(args: argparse.Namespace) -> int:
    files = [str(Path(f).absolute()) for f in args.files] or None

    def local(catalog: Any, lake: Any) -> Any:
        return catalog.index(lake, files, rebuild=args.rebuild)

    def remote(client: Any) -> Any:
        from storage.lake import lake_from_section

        lake = lake_from_section(_config(args).section("lake"), args.lake)
        paths = [lake.relative(Path(f)) for f in files] if files else None
        return client.index(paths, rebuild=args.rebuild, timeout=3600.0)

    for f in args.files:
        if not Path(f).is_file():
            raise UserError(f"no such file to index: {f}")
    report = _with_catalog(args, write=True, local=local, remote=remote)
    if args.json:
        print(json.dumps(report.to_dict()))
    else:
        print(f"indexed {report.indexed} file(s), {report.unchanged} unchanged, {report.removed} removed, "
              f"{report.sessions} session(s) updated in {report.seconds:.2f} s")
        for path, error in report.errors:
            print(f"  not indexed: {path}: {error}", file=sys.stderr)
        if report.partial:
            print(f"  {len(report.partial)} unfinished file(s) (.mcap.part): run `neurogaze lake recover`",
                  file=sys.stderr)
    return 1 if report.errors else 0


# --- lake recover -------------------------------------------------------------------------------------


def _cmd_recover(args: argparse.Namespace) -> int:
    from storage.lake import LakeError
    from storage.recover import recover_file, recover_lake

    config = _config(args)
    try:
        if args.files:
            reports = []
            for f in args.files:
                reports.append(recover_file(f, args.out if len(args.files) == 1 else None,
                                            remove_partial=args.remove_partial))
        else:
            reports = recover_lake(_lake(args, config), remove_partial=args.remove_partial)
    except LakeError as exc:
        raise UserError(str(exc)) from None
    failed = [r for r in reports if r.skipped and r.skipped != "already recovered"]
    if args.json:
        print(json.dumps([r.to_dict() for r in reports]))
    else:
        if not reports:
            print("no unfinished files")
        for r in reports:
            if r.skipped:
                print(f"{r.source}: skipped: {r.skipped}")
            else:
                print(f"{r.source} -> {r.output}: {r.messages} messages in {r.chunks} chunks kept, "
                      f"{r.damaged_chunks} damaged chunk(s) skipped, {r.lost} lost by sequence number; {r.ended}")
        if any(not r.skipped for r in reports):
            print("index the recovered files with `neurogaze lake index`", file=sys.stderr)
    return 1 if failed else 0


# --- lake sql / ls ----------------------------------------------------------------------------------


def _params(args: argparse.Namespace) -> list[Any] | dict[str, Any] | None:
    if args.param and args.named_param:
        raise UserError("give parameters either by position (-p VALUE) or by name (-P NAME=VALUE), not both")
    if args.named_param:
        named = {}
        for item in args.named_param:
            name, sep, value = item.partition("=")
            if not sep or not name:
                raise UserError(f"-P expects NAME=VALUE, got {item!r}")
            named[name] = value
        return named
    return list(args.param) if args.param else None


def _run_query(args: argparse.Namespace, sql: str, params: Any) -> Any:
    return _with_catalog(
        args, write=False,
        local=lambda catalog, _lake: catalog.query(sql, params, max_rows=args.max_rows),
        remote=lambda client: client.sql(sql, params, max_rows=args.max_rows),
    )


def _cmd_sql(args: argparse.Namespace) -> int:
    from storage.queries import NAMED_QUERIES, named_query

    if args.list:
        for q in NAMED_QUERIES:
            extra = f"  (-P {' -P '.join(p + '=...' for p in q.params)})" if q.params else ""
            print(f"{q.name}: {q.doc}{extra}\n    {q.sql}\n")
        return 0
    if args.named:
        if args.sql:
            raise UserError("give either SQL or --named NAME, not both")
        try:
            query = named_query(args.named)
        except KeyError as exc:
            raise UserError(str(exc.args[0])) from None
        sql = query.sql
        params = _params(args)
        missing = [p for p in query.params if not isinstance(params, dict) or p not in params]
        if missing:
            raise UserError(f"named query {query.name} needs {', '.join('-P ' + p + '=...' for p in missing)}")
    elif args.sql:
        sql, params = args.sql, _params(args)
    else:
        raise UserError("give the SQL to run, e.g. neurogaze lake sql \"SELECT * FROM sessions\" (or --named, --list)")
    result = _run_query(args, sql, params)
    sys.stdout.write(result.format(args.format))
    return 0


def _cmd_ls(args: argparse.Namespace) -> int:
    where, params = [], []
    for column in ("subject", "experiment"):
        value = getattr(args, column)
        if value:
            where.append(f"{column} = ?")
            params.append(value)
    sql = ("SELECT session_id, subject, experiment, started_at, round(duration_s, 1) AS duration_s, recordings, "
           "messages, lost, recovered FROM sessions"
           + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY started_at, session_id")
    result = _run_query(args, sql, params or None)
    sys.stdout.write(result.format(args.format))
    return 0


# --- lake export / check --------------------------------------------------------------------------------


def _cmd_export(args: argparse.Namespace) -> int:
    from storage.export import export_session
    from storage.lake import LakeError

    config = _config(args)
    lake = _lake(args, config)
    try:
        report = export_session(lake, args.session, args.format, args.out)
    except LakeError as exc:
        raise UserError(str(exc)) from None
    if args.json:
        print(json.dumps(report))
    else:
        for path in report["files"]:  # type: ignore[union-attr]
            print(path)
        filled = report.get("filled_samples")
        if filled and any(filled.values()):  # type: ignore[union-attr]
            print(f"samples missing from the recording, interpolated in the BDF: {filled}", file=sys.stderr)
    return 0


def _cmd_check(args: argparse.Namespace) -> int:
    from storage.mcap_reader import ReadError, read_summary, verify_file

    out = {}
    for f in args.files:
        try:
            report = verify_file(f)
            summary = read_summary(f)
        except ReadError as exc:
            raise UserError(str(exc)) from None
        out[f] = {**report.to_dict(), "library": summary.library, "compression": list(summary.compression),
                  "attachments_index": [a.name for a in summary.attachments]}
    print(json.dumps(out if len(out) > 1 else next(iter(out.values())), indent=None))
    return 0


# --- lake report ---------------------------------------------------------------------------------------

_REPORT_SQL = ("SELECT r.path, coalesce(bool_or(p.phase = 'test'), false) AS has_test FROM recordings r "
               "LEFT JOIN phases p USING (path) WHERE r.session_id = ? GROUP BY r.path ORDER BY r.path")


def _cmd_report(args: argparse.Namespace) -> int:
    from storage.lake import LakeError
    from storage.session_report import make_session_report, report_dir

    session = args.session
    if session.endswith(".mcap"):  # a file, catalogued or not
        if not Path(session).is_file():
            raise UserError(f"no such session file: {session}")
        files = [Path(session)]
    else:
        lake = _lake(args, _config(args))
        result = _with_catalog(args, write=False, local=lambda catalog, _lake: catalog.query(_REPORT_SQL, [session]),
                               remote=lambda client: client.sql(_REPORT_SQL, [session]))
        if not result.rows:
            raise UserError(f"no session {session!r} in the catalog of {lake.root} (see `neurogaze lake ls`; "
                            "`neurogaze lake index` adds files recorded since)")
        files = [lake.absolute(path) for path, has_test in result.rows if has_test]
        if not files:
            raise UserError(f"session {session} has no test phase (calibration only, or stopped before it): "
                            "nothing to report")
    written = []
    for f in files:
        out = None
        if args.out:
            out = Path(args.out) if len(files) == 1 else Path(args.out) / report_dir(f).name
        try:
            written.append(str(make_session_report(f, out)))
        except (LakeError, ValueError) as exc:
            raise UserError(str(exc)) from None
        except OSError as exc:
            raise UserError(f"cannot write the report of {f}: {exc.strerror or exc}") from None
    if args.json:
        print(json.dumps({"session": session, "reports": written}))
    else:
        for path in written:
            print(path)
    return 0


# --- lake serve ---------------------------------------------------------------------------------------


def _cmd_serve(args: argparse.Namespace) -> int:
    from services.catalog.__main__ import run_args

    return int(run_args(args, prog="neurogaze lake"))


# --- registration -------------------------------------------------------------------------------------


def _recorder_command(args: argparse.Namespace) -> int:
    from services.recorder.__main__ import run_args

    return int(run_args(args))


def register(subparsers: Any) -> None:
    """Add ``neurogaze recorder`` and ``neurogaze lake ...`` to the command line."""
    from services.recorder.__main__ import parser as recorder_parser

    # The service's own flags, parsed here (an argparse.REMAINDER pass-through would refuse flags
    # that come first, python/cpython#61252).
    recorder = recorder_parser()
    p = subparsers.add_parser("recorder", parents=[recorder], add_help=False, description=recorder.description,
                              help="run the recorder service: one MCAP file per session (python -m services.recorder)")
    p.set_defaults(func=_recorder_command)

    lake = subparsers.add_parser("lake", help="the data lake: MCAP sessions, the DuckDB catalog, SQL, export",
                                 description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = lake.add_subparsers(dest="lake_command", metavar="COMMAND")
    sub.required = True

    from services.catalog.__main__ import parser as catalog_parser

    p = sub.add_parser("serve", parents=[catalog_parser()], add_help=False,
                       help="run the catalog owner: hold the catalog, answer SQL and index requests over Zenoh")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser("index", help="(re)build the catalog from the lake's MCAP files")
    p.add_argument("files", nargs="*", metavar="FILE", help="index only these finished files (default: the whole lake)")
    p.add_argument("--rebuild", action="store_true", help="empty the catalog first and index every file")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_index)

    p = sub.add_parser("recover", help="finish session files a crash left unfinished (.mcap.part)")
    p.add_argument("files", nargs="*", metavar="FILE", help="files to recover (default: every .mcap.part of the lake)")
    p.add_argument("--out", metavar="FILE", help="output file (one input only; default: x.mcap beside x.mcap.part)")
    p.add_argument("--remove-partial", action="store_true", help="delete the .part file once the output reads back")
    p.add_argument("--json", action="store_true", help="print the reports as JSON")
    _lake_arguments(p, zenoh=False)
    p.set_defaults(func=_cmd_recover)

    p = sub.add_parser("sql", help="run a read-only SQL query on the catalog")
    p.add_argument("sql", nargs="?", help="one SELECT statement (parameters as ? or $1, or $name)")
    p.add_argument("-p", "--param", action="append", default=[], metavar="VALUE", help="positional parameter (repeatable)")
    p.add_argument("-P", "--named-param", action="append", default=[], metavar="NAME=VALUE",
                   help="named parameter for $NAME (repeatable)")
    p.add_argument("--named", metavar="NAME", help="run a named example query (see --list)")
    p.add_argument("--list", action="store_true", help="list the named example queries")
    p.add_argument("--format", choices=("table", "csv", "json"), default="table")
    p.add_argument("--max-rows", type=int, default=None, help="stop after this many rows")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_sql)

    p = sub.add_parser("ls", help="list the sessions in the catalog")
    p.add_argument("--subject")
    p.add_argument("--experiment")
    p.add_argument("--format", choices=("table", "csv", "json"), default="table")
    p.set_defaults(max_rows=None)
    _lake_arguments(p)
    p.set_defaults(func=_cmd_ls)

    p = sub.add_parser("export", help="export a session as BDF (MNE, EEGLAB), CSV or Parquet (pandas)")
    p.add_argument("session", help="session id, or the path of one .mcap file")
    p.add_argument("--format", choices=("bdf", "csv", "parquet"), required=True)
    p.add_argument("--out", default=".", metavar="DIR", help="output folder (default: here)")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    _lake_arguments(p, zenoh=False)
    p.set_defaults(func=_cmd_export)

    p = sub.add_parser("report", help="make a session's report (report.html and figures) beside its MCAP file")
    p.add_argument("session", help="session id (found in the catalog), or the path of one .mcap file")
    p.add_argument("--out", metavar="DIR", help="write the report into DIR (default: <session>.report/ beside the file)")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("check", help="read session files back with CRC validation and decode every message")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.set_defaults(func=_cmd_check)
