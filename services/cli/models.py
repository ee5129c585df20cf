"""Models over months on the command line: the trainer, retraining on request, the registry, the study.

::

    neurogaze trainer --lake DIR [--name trainer-a] [--schedule "0 3 * * 1"] [--subject B]   # the trainer service
    neurogaze retrain --subject B [--inputs eeg|emg] [--session ID ...] [--set-hyper order=3] [--no-wait]
    neurogaze models ls [--subject B] | show VERSION | register FILE --subject B [--promote] | promote VERSION
    neurogaze models jobs [--subject B] [--state queued|running|done|failed] | job JOB_ID
    neurogaze study --subjects A B C --months 0 2 --out DIR [--trials 3] [--train-seconds 60] [--test-seconds 30]
                    [--reference filtered|raw]
                    [--lake DIR]

``retrain`` asks the registry's owner (the catalog owner, ``neurogaze lake serve``) over Zenoh for a
job, which it hands to one of the running trainers, and waits for the job to end.  ``models``
commands open the catalog themselves when they can and go through the owner when it holds it (as the
``lake`` commands do); a promotion through the owner is announced to the decoders.  ``study``
reproduces the paper's Tables I and II, Fig. 3 and a drift figure (offline: it starts no service).
"""

from __future__ import annotations

import argparse
import getpass
import json
import socket
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.cli import UserError

__all__ = ["register"]


# --- registry access -----------------------------------------------------------------------------------


def _lake_arguments(p: argparse.ArgumentParser) -> None:
    from shared.service.config import add_config_arguments

    p.add_argument("--lake", metavar="DIR", help="lake root (default: $NEUROGAZE_LAKE, [lake] root, "
                   "~/.local/share/neurogaze/lake)")
    p.add_argument("--via", choices=("auto", "local", "owner"), default="auto",
                   help="open the catalog here (local), ask the catalog owner over Zenoh (owner), or local unless "
                        "the owner holds it (auto, default)")
    p.add_argument("--owner-timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the owner (default 5)")
    add_config_arguments(p)


def _config(args: argparse.Namespace) -> Any:
    from shared.service.config import ConfigError, config_from_args

    try:
        return config_from_args(args)
    except ConfigError as exc:
        raise UserError(str(exc)) from None


def _through_owner(args: argparse.Namespace, config: Any, fn: Callable[[Any], Any], why: str, *,
                   timeout: float = 60.0) -> Any:
    from shared.service.bus import BusError, ZenohSettings, open_session
    from shared.service.config import ConfigError
    from storage.lake import LakeError
    from storage.registry.client import RegistryClient

    try:
        session = open_session(ZenohSettings.from_config(config))
    except (BusError, ConfigError) as exc:
        raise UserError(f"{why}, and Zenoh cannot be reached: {exc}") from None
    try:
        client = RegistryClient(session, config.site, timeout=timeout)
        if not client.wait(args.owner_timeout):
            raise UserError(f"{why}, and no catalog owner (`neurogaze lake serve`) is up on site {config.site!r} "
                            f"after {args.owner_timeout:g} s")
        try:
            return fn(client)
        except LakeError as exc:
            raise UserError(str(exc)) from None
    finally:
        session.close()


def _with_registry(args: argparse.Namespace, fn: Callable[[Any], Any], *, write: bool) -> Any:
    """Run ``fn(registry)`` on the catalog file (a :class:`Registry`) or through its owner (a client)."""
    from storage.catalog import Catalog, CatalogLocked
    from storage.lake import LakeError, lake_from_section
    from storage.registry import Registry

    config = _config(args)
    try:
        lake = lake_from_section(config.section("lake"), args.lake)
    except LakeError as exc:
        raise UserError(str(exc)) from None
    if args.via == "owner":
        return _through_owner(args, config, fn, "asked to go through the catalog owner")
    if not lake.catalog.is_file() and args.via == "auto" and not write:
        return _through_owner(args, config, fn, f"there is no catalog at {lake.catalog}")
    try:
        with Catalog(lake.catalog, read_only=not write) as catalog:
            registry = Registry(catalog, lake)
            try:
                return fn(registry)
            finally:
                registry.close()
    except CatalogLocked as exc:
        if args.via == "local":
            raise UserError(str(exc)) from None
        return _through_owner(args, config, fn, f"the catalog {lake.catalog} is held by another process")
    except LakeError as exc:
        raise UserError(str(exc)) from None


def _when(ns: int | None) -> str:
    from datetime import datetime, timezone

    if ns is None:
        return "-"
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S")


def _num(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


# --- models ---------------------------------------------------------------------------------------------


def _cmd_models_ls(args: argparse.Namespace) -> int:
    def fn(reg: Any) -> Any:
        currents = {v for _, _, v in reg.currents()}
        return [(e, e.model_version in currents) for e in reg.models(args.subject, args.inputs)]

    rows = _with_registry(args, fn, write=False)
    if args.json:
        print(json.dumps([{**e.to_dict(), "current": cur} for e, cur in rows]))
        return 0
    print(f"{'version':<17}{'subject':<9}{'inputs':<7}{'cur':<4}{'order':>5}{'m':>3}  {'val. CC':>7}  "
          f"{'registered':<20}{'source':<8}trained on")
    for e, cur in rows:
        print(f"{e.model_version:<17}{e.subject:<9}{e.inputs:<7}{'*' if cur else '':<4}{e.model_order or 0:>5}"
              f"{e.n_inputs or 0:>3}  {_num(e.validation_cc):>7}  {_when(e.registered_ns):<20}{e.source:<8}"
              f"{', '.join(e.training_sessions) or '-'}")
    print(f"({len(rows)} model{'s' if len(rows) != 1 else ''}; * = current)")
    return 0


def _cmd_models_show(args: argparse.Namespace) -> int:
    entry = _with_registry(args, lambda reg: reg.model(args.version), write=False)
    print(json.dumps(entry.to_dict(), indent=1))
    return 0


def _cmd_models_register(args: argparse.Namespace) -> int:
    path = Path(args.file)
    try:
        payload = path.read_bytes()
    except OSError as exc:
        raise UserError(f"cannot read model file {args.file!r}: {exc.strerror or exc}") from None

    def fn(reg: Any) -> Any:
        entry = reg.register(payload, subject=args.subject, training_sessions=args.session or (), source="manual")
        promotion = reg.promote(entry.model_version, reason=args.reason or f"registered from {path.name}") if args.promote else None
        return entry, promotion

    entry, promotion = _with_registry(args, fn, write=True)
    print(f"registered {entry.inputs.upper()} model {entry.model_version} for subject {entry.subject} ({entry.file})")
    if promotion is not None:
        print(_promotion_line(promotion))
    return 0


def _promotion_line(p: Any) -> str:
    d = p.to_dict() if hasattr(p, "to_dict") else dict(p)
    if not d.get("changed", True):
        return f"model {d['model_version']} is already the current {d['inputs'].upper()} model of subject {d['subject']}"
    tail = "; announced to the decoders" if d.get("announced") else ""
    return (f"promoted {d['model_version']} as the current {d['inputs'].upper()} model of subject {d['subject']} "
            f"(was {d.get('previous_version') or 'none'}){tail}")


def _cmd_models_promote(args: argparse.Namespace) -> int:
    def fn(reg: Any) -> Any:
        if hasattr(reg, "call"):  # through the owner: it announces the promotion
            return reg.call("promote", version=args.version, reason=args.reason or "promoted by hand")
        return reg.promote(args.version, reason=args.reason or "promoted by hand")

    result = _with_registry(args, fn, write=True)
    print(_promotion_line(result))
    if not isinstance(result, dict):
        print("(no catalog owner holds the catalog, so nothing was announced; decoders fetch it when they start)")
    return 0


def _job_line(j: Any) -> str:
    return (f"{j.job_id:<13}{j.subject:<9}{j.inputs:<6}{j.trigger_kind:<10}{j.state:<9}{(j.outcome or '-'):<12}"
            f"{(j.trainer or '-'):<28}{_when(j.queued_ns):<21}{_num(j.seconds, 1):>7}  {_num(j.current_cc)} -> "
            f"{_num(j.candidate_cc)}")


def _cmd_models_jobs(args: argparse.Namespace) -> int:
    jobs = _with_registry(args, lambda reg: reg.jobs(args.subject, args.state, args.limit), write=False)
    if args.json:
        print(json.dumps([j.to_dict() for j in jobs]))
        return 0
    print(f"{'job':<13}{'subject':<9}{'in':<6}{'trigger':<10}{'state':<9}{'outcome':<12}{'trainer':<28}"
          f"{'queued (UTC)':<21}{'seconds':>7}  held-out CC current -> candidate")
    for j in jobs:
        print(_job_line(j))
    return 0


def _print_job(job: Any, log: list[dict[str, Any]]) -> None:
    print(f"job {job.job_id}: subject {job.subject}, {job.inputs.upper()}, {job.trigger_kind} ({job.reason})")
    print(f"  state {job.state}" + (f", {job.outcome}" if job.outcome else "") + (f", on {job.trainer}" if job.trainer else "")
          + (f", {job.seconds:.1f} s" if job.seconds is not None else ""))
    if job.candidate_version:
        print(f"  held-out CC: current {job.current_version or 'none'} {_num(job.current_cc)}, candidate "
              f"{job.candidate_version} {_num(job.candidate_cc)}")
    if job.error:
        print(f"  error: {job.error}")
    for line in log:
        print(f"  {_when(line['logged_ns'])}  {line['level']:<7} {line['message']}")


def _cmd_models_job(args: argparse.Namespace) -> int:
    job, log = _with_registry(args, lambda reg: (reg.job(args.job_id), reg.job_log(args.job_id)), write=False)
    if args.json:
        print(json.dumps({**job.to_dict(), "log": log}))
    else:
        _print_job(job, log)
    return 0


# --- retrain --------------------------------------------------------------------------------------------


def _hyper(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise UserError(f"--set-hyper expects NAME=VALUE (e.g. order=3), got {item!r}")
        try:
            out[name.strip()] = json.loads(value)
        except ValueError:
            out[name.strip()] = value
    return out


def _cmd_retrain(args: argparse.Namespace) -> int:
    from storage.retraining import RetrainError, pipeline_config

    params: dict[str, Any] = {}
    if args.session:
        params["sessions"] = args.session
    if args.set_hyper:
        params["hyperparameters"] = _hyper(args.set_hyper)
        try:
            pipeline_config(args.inputs, params["hyperparameters"])
        except RetrainError as exc:
            raise UserError(str(exc)) from None
    if args.force:
        params["force"] = True
    who = f"neurogaze retrain ({getpass.getuser()}@{socket.gethostname()})"
    config = _config(args)

    def fn(client: Any) -> Any:
        out = client.call("retrain", subject=args.subject, inputs=args.inputs, reason=args.reason or "requested by hand",
                          requested_by=who, parameters=params)
        from storage.registry import Job

        job = Job.from_dict(out["job"])
        if not out["created"]:
            print(f"a {job.inputs.upper()} job of subject {job.subject} is already {job.state}: {job.job_id}; following it",
                  file=sys.stderr)
        else:
            print(f"job {job.job_id} queued", file=sys.stderr)
        if args.no_wait:
            return job, []
        trainers = client.status()["trainers"]
        if not trainers:
            print("no trainer is running (`neurogaze trainer`): the job waits in the queue", file=sys.stderr)
        try:
            job = client.wait_job(job.job_id, args.timeout)
        except TimeoutError as exc:
            raise UserError(f"{exc} (trainers up: {', '.join(trainers) or 'none'}); follow it with "
                            f"`neurogaze models job {job.job_id}`") from None
        return job, client.job_log(job.job_id)

    job, log = _through_owner(args, config, fn, "retraining needs the registry and the trainers")
    if args.json:
        print(json.dumps({**job.to_dict(), "log": log}))
    else:
        _print_job(job, log)
    return 1 if job.state == "failed" else 0


# --- study ----------------------------------------------------------------------------------------------


def _cmd_study(args: argparse.Namespace) -> int:
    from shared.report import write_report
    from shared.study import StudyPlan, run_study

    try:
        plan = StudyPlan(subjects=tuple(args.subjects), months=tuple(float(m) for m in args.months), trials=args.trials,
                         train_s=args.train_seconds, test_s=args.test_seconds, experiments=tuple(args.experiments),
                         istar_subjects=tuple(args.istar_subjects), table2_subjects=tuple(args.table2_subjects),
                         eeg_rate=args.eeg_rate, seed=args.seed, reference=args.reference)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    for s in plan.subjects:
        from storage.lake import LakeError, check_name

        try:
            check_name(s, "subject")
        except LakeError as exc:
            raise UserError(str(exc)) from None

    def progress(text: str) -> None:
        if not args.quiet:
            print(f"[study] {text}", file=sys.stderr, flush=True)

    source = None
    if args.lake:
        source = _lake_source(args, plan, progress)
    try:
        result = run_study(plan, source=source, progress=progress)
    except ValueError as exc:  # a fit refusing the data (too short a recording for the block rows, ...)
        raise UserError(f"the study could not fit a model: {exc}") from None
    try:
        written = write_report(result, args.out)
    except OSError as exc:
        raise UserError(f"cannot write the report into {args.out}: {exc.strerror or exc}") from None
    from shared.study import table1, table2

    if args.json:
        print(json.dumps({"files": written, "seconds": result.seconds, "fits": result.fits,
                          "table1": [r.csv_row() for r in table1(result)], "table2": [r.csv_row() for r in table2(result)]}))
        return 0
    for title, rows in (("Table I", table1(result)), (f"Table II (month {plan.months[-1]:g})", table2(result))):
        print(title)
        print(f"  {'inputs':<7}{'data':<16}" + "".join(f"{h:>15}" for h in ("CC_x", "CC_y", "CC_z", "RMSE_x cm", "RMSE_y cm", "RMSE_z cm")))
        for r in rows:
            cells = [f"{r.mean[k]:.2f} ± {r.std[k]:.2f}" for k in ("cc_x", "cc_y", "cc_z", "rmse_x_cm", "rmse_y_cm", "rmse_z_cm")]
            print(f"  {r.inputs:<7}{'Experiment ' + r.experiment:<16}" + "".join(f"{c:>15}" for c in cells))
    print(f"{result.fits} models fitted in {result.seconds:.1f} s; wrote {', '.join(sorted(Path(p).name for p in written.values()))} "
          f"in {args.out}")
    return 0


def _lake_source(args: argparse.Namespace, plan: Any, progress: Callable[[str], None]) -> Any:
    """Record the plan's sessions into the lake (those not there yet), index them, and read them back."""
    from storage.catalog import Catalog, CatalogLocked
    from storage.lake import Lake, LakeError
    from storage.synthetic_sessions import lake_source, record_study

    lake = Lake(Path(args.lake))
    try:
        lake.ensure_writable()
        counts = record_study(lake, plan, progress=progress)
        progress(f"lake {lake.root}: {counts['recorded']} sessions recorded, {counts['present']} already there")
        catalog = Catalog(lake.catalog)
    except CatalogLocked as exc:
        raise UserError(f"{exc} (the study indexes its sessions itself: stop the owner or use another lake)") from None
    except LakeError as exc:
        raise UserError(str(exc)) from None
    catalog.index(lake)
    return lake_source(lake, catalog.query, plan)


# --- registration -----------------------------------------------------------------------------------------


def _trainer_command(args: argparse.Namespace) -> int:
    from services.trainer.__main__ import run_args

    return int(run_args(args))


def register(subparsers: Any) -> None:
    """Add ``neurogaze trainer``, ``retrain``, ``models ...`` and ``study``."""
    from services.trainer.__main__ import parser as trainer_parser
    from shared.service.config import add_config_arguments

    trainer = trainer_parser()
    p = subparsers.add_parser("trainer", parents=[trainer], add_help=False, description=trainer.description,
                              help="run a trainer: retraining jobs from the lake (python -m services.trainer)")
    p.set_defaults(func=_trainer_command)

    p = subparsers.add_parser("retrain", help="retrain a subject's model now (a job for the trainers) and wait for it")
    p.add_argument("--subject", required=True)
    p.add_argument("--inputs", choices=("eeg", "emg"), default="eeg")
    p.add_argument("--session", action="append", metavar="ID", help="train on this session's calibration (repeatable; "
                   "default: the newest session)")
    p.add_argument("--set-hyper", action="append", default=[], metavar="NAME=VALUE",
                   help="a decoder hyper-parameter for this job, e.g. order=3 or block_rows=30 (repeatable)")
    p.add_argument("--reason", help="why (kept with the job)")
    p.add_argument("--force", action="store_true", help="fit even if no session is newer than the current model's")
    p.add_argument("--no-wait", action="store_true", help="queue the job and return")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for the job (default 600)")
    p.add_argument("--owner-timeout", type=float, default=5.0, metavar="S", help="seconds to wait for the owner")
    p.add_argument("--json", action="store_true")
    add_config_arguments(p)
    p.set_defaults(func=_cmd_retrain)

    models = subparsers.add_parser("models", help="the model registry: models, promotions, retraining jobs",
                                   description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = models.add_subparsers(dest="models_command", metavar="COMMAND")
    sub.required = True
    p = sub.add_parser("ls", help="registered models (current ones starred)")
    p.add_argument("--subject")
    p.add_argument("--inputs", choices=("eeg", "emg"))
    p.add_argument("--json", action="store_true")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_models_ls)
    p = sub.add_parser("show", help="one model's registry entry")
    p.add_argument("version")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_models_show)
    p = sub.add_parser("register", help="register a model file (from `neurogaze fit` or a session)")
    p.add_argument("file")
    p.add_argument("--subject", required=True)
    p.add_argument("--session", action="append", metavar="ID", help="its training session (repeatable)")
    p.add_argument("--promote", action="store_true", help="also make it the subject's current model")
    p.add_argument("--reason")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_models_register)
    p = sub.add_parser("promote", help="make a registered model its subject's current model")
    p.add_argument("version")
    p.add_argument("--reason")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_models_promote)
    p = sub.add_parser("jobs", help="retraining jobs, newest first")
    p.add_argument("--subject")
    p.add_argument("--state", choices=("queued", "running", "done", "failed"))
    p.add_argument("--limit", type=int, default=50)
    p.add_argument("--json", action="store_true")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_models_jobs)
    p = sub.add_parser("job", help="one job with its log")
    p.add_argument("job_id")
    p.add_argument("--json", action="store_true")
    _lake_arguments(p)
    p.set_defaults(func=_cmd_models_job)

    p = subparsers.add_parser("study", help="reproduce the paper's study: Tables I and II, Fig. 3, drift (offline)")
    p.add_argument("--subjects", nargs="+", default=["A", "B", "C"], metavar="S")
    p.add_argument("--months", nargs="+", type=float, default=[0.0, 2.0], metavar="M",
                   help="months of the rounds: models trained at the first, tested at each (default 0 2)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for table1.csv, table2.csv, fig3.png, drift.png, report.html")
    p.add_argument("--trials", type=int, default=3, help="trials per experiment and subject (default 3, the paper's)")
    p.add_argument("--train-seconds", type=float, default=60.0, help="training phase, two recordings of half (default 60)")
    p.add_argument("--test-seconds", type=float, default=30.0, help="each test (default 30)")
    p.add_argument("--experiments", nargs="+", choices=("I", "II"), default=["I", "II"], help="every subject's experiments")
    p.add_argument("--istar-subjects", nargs="*", default=["B"], metavar="S", help="who also completes Experiment I* (default B)")
    p.add_argument("--table2-subjects", nargs="*", default=["B"], metavar="S", help="whose later months make Table II (default B)")
    p.add_argument("--eeg-rate", type=float, default=2048.0, help="synthetic amplifier rate, resampled to 500 Hz (default 2048)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--reference", choices=("filtered", "raw"), default="filtered",
                   help="score against the tracker low-passed like the training targets (default: the paper's "
                        "tables) or as measured (raw: what a user feels)")
    p.add_argument("--lake", metavar="DIR", help="record the sessions into this lake (those already there are "
                   "reused) and take them from it")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--json", action="store_true", help="print one JSON object (files, tables)")
    p.set_defaults(func=_cmd_study)
