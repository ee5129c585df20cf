"""``python -m services.recorder`` / ``neurogaze recorder``: every stream of a site into one MCAP file per session.

A thin shell around :class:`storage.recorder.Recorder`::

    neurogaze recorder --lake DIR                       # every session announced on session/events
    neurogaze recorder --lake DIR --session-id ID --subject B --experiment I   # this session, then exit

One Zenoh subscription on ``neurogaze/<site>/**`` (``@svc`` keys excluded by Zenoh) feeds a bounded
FIFO channel (``[recorder] queue_capacity``; when full, Zenoh's delivery waits and, through the
publishers' reliable + block congestion control, so do they: nothing is dropped, dora-rs #3282's
lesson) drained by one worker thread that decodes, counts and writes.  The main thread closes chunks
that are due (a chunk per ``chunk_interval_s``), ends sessions after their grace period and watches
free space.  Health (``neurogaze/<site>/@svc/recorder/health``) reports, per key, messages, lost,
reordered and malformed while recording, and counters ``recording``, ``bytes_written``,
``session_lost``, ``files_finished``, ``outside_session``, ``other_session``, ``unknown_key``.

On SIGINT/SIGTERM the subscription is undeclared, what is queued is written, and the file is
finished (summary, indexes).  After each finished file, off the recording path, its report is made
beside it (``<session>.report/report.html``, by a child process at niceness 10; ``--no-report``
turns it off; counters ``reports_written``, ``reports_failed``; none is started once the recorder
is stopping), then the catalog owner (``neurogaze lake serve``), if one is up, is asked to index it.

Exit codes: 0 after a clean stop or the end of its session; 2 for a configuration or Zenoh problem;
3 when the lake cannot be written (unwritable root, disk full: the file is left recoverable and the
error names the ``neurogaze lake recover`` command), so whoever runs the session notices.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

from services.recorder.after_file import REPORT_TIMEOUT_S, AfterFile
from shared.service.config import add_config_arguments

if TYPE_CHECKING:  # the heavy imports (Zenoh, DuckDB) wait until the recorder runs, not for `neurogaze --help`
    from shared.service import Service

NAME = "recorder"
EXIT_LAKE = 3
_BURST_S = 0.02
_MAX_BURST = 1024  # messages written under one hold of the recorder's lock (its timer waits that long)

__all__ = ["NAME", "EXIT_LAKE", "parser", "run", "run_args", "main"]


def run(svc: Service, args: argparse.Namespace) -> int:
    """The recorder's body: subscribe, record until stopped or its session ends, finish the file."""
    import zenoh

    from shared import keys
    from storage.lake import LakeError, lake_from_section
    from storage.recorder import Recorder, RecorderOptions

    cfg = svc.config.section("recorder")
    sys.setswitchinterval(float(cfg["gil_switch_interval_s"]))  # throughput over wake-up latency
    try:
        lake = lake_from_section(svc.config.section("lake"), args.lake)
        options = RecorderOptions.from_section(cfg)
    except (LakeError, ValueError) as exc:
        print(f"{NAME}: error: {exc}", file=sys.stderr)
        return EXIT_LAKE
    report = not getattr(args, "no_report", False)
    after = AfterFile(svc, lake, index=bool(cfg["index"]), report=report) if cfg["index"] or report else None
    recorder = Recorder(
        lake, svc.site, options,
        session_id=str(cfg["session_id"]), subject=str(cfg["subject"]), experiment=str(cfg["experiment"]),
        recorder_config={k: v for k, v in svc.config.values.items()},
        stats=svc.stats, health_window=int(svc.config.section("service")["health_window"]),
        on_finished=after.submit if after is not None else None, log=svc.log,
    )
    try:
        recorder.start()
    except LakeError as exc:
        print(f"{NAME}: error: {exc}", file=sys.stderr)
        svc.log.error("cannot record", extra={"error": str(exc)})
        return EXIT_LAKE
    session = svc.session
    assert session is not None
    key = keys.all_streams(svc.site)
    subscriber = session.declare_subscriber(key, zenoh.handlers.FifoChannel(int(cfg["queue_capacity"])))
    channel = subscriber.handler  # receive through the handler: the subscriber stays free to undeclare

    def drain() -> None:
        on_samples = recorder.on_samples
        while True:
            try:
                sample = channel.recv()
            except Exception:  # the channel closed: the subscriber was undeclared and drained
                return
            burst = []
            closed = False
            while sample is not None:
                burst.append((str(sample.key_expr), sample.payload.to_bytes()))
                if len(burst) >= _MAX_BURST:
                    on_samples(burst, time.time_ns())
                    burst = []
                try:
                    sample = channel.try_recv()
                except Exception:  # closed under us (undeclared on stop, or a full disk): keep the burst
                    sample, closed = None, True
            on_samples(burst, time.time_ns())
            if closed:
                return
            # Let messages gather, then write them in one burst: a recorder needs no low latency, and
            # a burst runs with warm caches at about half the CPU per message of one wake-up each
            # (measured in benchmarks/bench_recorder.py).  The queue holds 180 ms even at 10x real time.
            time.sleep(_BURST_S)

    worker = threading.Thread(target=drain, name="recorder", daemon=True)
    worker.start()
    svc.ready()
    svc.log.info("recording", extra={"key": key, "lake": str(lake.root), "session_id": recorder.fixed_session,
                                     "file": str(recorder.recording or "")})
    while not svc.stopping.is_set() and not recorder.done.is_set():
        svc.stopping.wait(0.1)  # also the chunk clock: a chunk closes within 0.1 s of being due
        recorder.tick()
    reason = "recorder stopped" if svc.stopping.is_set() else "session end"
    try:
        subscriber.undeclare()
    except Exception:
        pass
    worker.join(float(svc.config.section("service")["shutdown_timeout_s"]))
    if recorder.failed is None:
        try:
            recorder.close(reason)
        except LakeError as exc:
            recorder.failed = exc
    if after is not None:
        # Stopped by a signal, whoever stopped us waits a little only: index, but start no report
        # (`neurogaze lake report` makes it later); at its session's end, finish the report first.
        stopped = svc.stopping.is_set()
        after.close(10.0 if stopped else REPORT_TIMEOUT_S, reports=not stopped)
    if recorder.failed is not None:
        print(f"{NAME}: error: {recorder.failed}", file=sys.stderr)
        return EXIT_LAKE
    return 0


def parser() -> argparse.ArgumentParser:
    """The recorder's flags on top of the service shell's."""
    p = argparse.ArgumentParser(prog="neurogaze recorder", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    p.add_argument("--lake", metavar="DIR", help="lake root (default: $NEUROGAZE_LAKE, [lake] root, "
                   "~/.local/share/neurogaze/lake)")
    p.add_argument("--session-id", help="record only this session, then exit (default: every session)")
    p.add_argument("--subject", help="subject of that session if its SESSION_START does not say")
    p.add_argument("--experiment", help="experiment of that session if its SESSION_START does not say")
    p.add_argument("--chunk-interval", type=float, metavar="S", help="seconds per chunk (default 1.0)")
    p.add_argument("--no-report", action="store_true",
                   help="make no report beside each finished file (default: <session>.report/report.html)")
    return p


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {"recorder.session_id": args.session_id, "recorder.subject": args.subject,
            "recorder.experiment": args.experiment, "recorder.chunk_interval_s": args.chunk_interval}


def run_args(args: argparse.Namespace) -> int:
    """Run the recorder for flags already parsed by :func:`parser` (``neurogaze recorder`` does)."""
    from shared.service import run_service

    return run_service(NAME, run, args, overrides=_overrides)


def main(argv: list[str] | None = None) -> int:
    return run_args(parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
