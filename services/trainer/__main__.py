"""``python -m services.trainer`` / ``neurogaze trainer``: retraining jobs from the lake.

A thin shell around :class:`services.trainer.core.TrainerCore`::

    neurogaze trainer --lake DIR [--name trainer-gpu1] [--schedule "0 3 * * 1"] [--subject B ...]

It reaches the registry through the catalog owner (``neurogaze lake serve``, the catalog's one
writer) and reads the session files from the lake root directly (the same folder, or the same share,
as the owner's).  Every ``[trainer] check_interval_s`` it checks the schedule and drift and submits
the jobs they call for (several trainers noticing the same slot or drift submit one job between them).

Jobs reach a trainer only as offers from the owner's dispatcher, a query to this trainer's queryable
``neurogaze/<site>/@svc/<name>/job``.  With a free slot (``[trainer] slots``) the trainer claims the
job at the registry and, if the claim succeeds, answers ``{"accepted": true}`` and runs it on a
thread of its own; otherwise it answers ``{"accepted": false, "reason": "busy" | "taken"}``.  Offers
are received on one worker thread (never on Zenoh's), so claiming, which is itself a query, does not
block Zenoh.  Stopping (SIGINT/SIGTERM) fails the jobs still running, with that reason.

Health counters: ``jobs_accepted``, ``jobs_refused_busy``, ``jobs_taken_elsewhere``, ``jobs_done``,
``jobs_failed``, ``jobs_promoted``, ``jobs_submitted``, ``checks``.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
from typing import TYPE_CHECKING, Any

from shared.service.config import add_config_arguments

if TYPE_CHECKING:
    from shared.service import Service

__all__ = ["parser", "run", "run_args", "main"]


def run(svc: Service, args: argparse.Namespace) -> int:
    """The trainer's body: serve offers, check schedule and drift, run jobs, until stopped."""
    import zenoh

    from services.trainer.core import TrainerCore, TrainerOptions
    from storage.lake import LakeError, lake_from_section
    from shared.keys import is_trainer, trainer_job as trainer_job_key
    from storage.registry.client import RegistryClient

    cfg = svc.config.section("trainer")
    if not is_trainer(svc.name):
        print(f"trainer: error: a trainer's name is 'trainer' or 'trainer-<suffix>', got {svc.name!r}", file=sys.stderr)
        return 2
    try:
        options = TrainerOptions.from_section(cfg)
        lake = lake_from_section(svc.config.section("lake"), getattr(args, "lake", None))
    except (ValueError, LakeError) as exc:
        print(f"trainer: error: {exc}", file=sys.stderr)
        return 2
    slots = max(1, int(cfg["slots"]))
    interval = max(0.05, float(cfg["check_interval_s"]))
    session = svc.session
    assert session is not None
    client = RegistryClient(session, svc.site, timeout=60.0)
    core = TrainerCore(svc.name, client, lake, options, log=svc.log)
    running: dict[str, threading.Thread] = {}
    lock = threading.Lock()

    def work(job: Any) -> None:
        try:
            ended = core.run_job(job)
            svc.stats.count("jobs_done" if ended.state == "done" else "jobs_failed")
            if ended.outcome == "promoted":
                svc.stats.count("jobs_promoted")
            svc.log.info("job ended", extra={"job": job.job_id, "state": ended.state, "outcome": ended.outcome,
                                             "candidate": ended.candidate_version, "error": ended.error,
                                             "seconds": ended.seconds})
        except Exception as exc:  # the owner unreachable at the end: its liveliness watch fails the job
            svc.stats.count("jobs_failed")
            svc.log.error("job could not be ended", extra={"job": job.job_id, "error": str(exc)})
        finally:
            with lock:
                running.pop(job.job_id, None)

    def answer(query: Any) -> None:
        def reply(data: dict[str, Any]) -> None:
            query.reply(str(query.key_expr), json.dumps(data).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)

        try:
            offer = json.loads(query.payload.to_bytes()) if query.payload is not None else {}
            job_id = str((offer.get("job") or {}).get("job_id") or "")
            if not job_id:
                reply({"accepted": False, "reason": "no job in the offer"})
                return
            with lock:
                busy = len(running) >= slots
            if busy:
                svc.stats.count("jobs_refused_busy")
                reply({"accepted": False, "reason": "busy"})
                return
            job = client.claim(job_id, svc.name)
            if job is None:
                svc.stats.count("jobs_taken_elsewhere")
                reply({"accepted": False, "reason": "taken"})
                return
            thread = threading.Thread(target=work, args=(job,), name=f"job {job_id}", daemon=True)
            with lock:
                running[job_id] = thread
            thread.start()
            svc.stats.count("jobs_accepted")
            svc.log.info("job accepted", extra={"job": job_id, "subject": job.subject, "inputs": job.inputs,
                                                "trigger": job.trigger_kind})
            reply({"accepted": True, "trainer": svc.name})
        except Exception as exc:  # a bad offer or an unreachable owner: refuse, and keep serving
            svc.log.warning("offer refused", extra={"error": str(exc)})
            try:
                reply({"accepted": False, "reason": f"error: {exc}"})
            except Exception:
                pass
        finally:
            query.drop()

    offers = session.declare_queryable(trainer_job_key(svc.site, svc.name), zenoh.handlers.FifoChannel(64))

    def serve() -> None:
        while True:
            try:
                query = offers.handler.recv()
            except Exception:  # undeclared: the trainer is stopping
                return
            answer(query)

    threading.Thread(target=serve, name="trainer offers", daemon=True).start()
    svc.ready()
    svc.log.info("trainer ready", extra={"lake": str(lake.root), "schedule": options.schedule, "slots": slots,
                                         "subjects": list(options.subjects), "check_interval_s": interval})
    owner_seen = False
    while not svc.stopping.is_set():
        if not owner_seen:
            owner_seen = client.wait(min(interval, 5.0))
            if not owner_seen:
                continue
            svc.log.info("registry reached")
        try:
            created = core.tick()
            svc.stats.count("checks")
            if created:
                svc.stats.count("jobs_submitted", len(created))
        except Exception as exc:  # the owner restarting, a lake file being written: next round
            svc.log.warning("check failed", extra={"error": str(exc)})
        svc.stopping.wait(interval)
    try:
        offers.undeclare()
    except Exception:
        pass
    with lock:
        left = list(running)
    for job_id in left:
        try:
            client.finish(job_id, "failed", trainer=svc.name, error=f"trainer {svc.name} stopped while running the job")
        except Exception:
            pass
    return 0


def parser() -> argparse.ArgumentParser:
    """The trainer's flags on top of the service shell's."""
    p = argparse.ArgumentParser(prog="neurogaze trainer", description=__doc__.split("\n\n")[0])
    add_config_arguments(p)
    p.add_argument("--lake", metavar="DIR", help="lake root holding the session files (default: $NEUROGAZE_LAKE, "
                   "[lake] root, ~/.local/share/neurogaze/lake)")
    p.add_argument("--name", help="service name, 'trainer' or 'trainer-<suffix>' (default: trainer-<host>-<pid>)")
    p.add_argument("--schedule", help="cron schedule in UTC, e.g. '0 3 * * 1' ('' for none; default [trainer] schedule)")
    p.add_argument("--subject", action="append", metavar="S", help="subject to watch (repeatable; default: every "
                   "subject with a current model)")
    p.add_argument("--slots", type=int, help="jobs run at once (default 1)")
    p.add_argument("--check-interval", type=float, metavar="S", help="seconds between schedule and drift checks (default 60)")
    return p


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    return {"trainer.name": args.name, "trainer.schedule": args.schedule, "trainer.subjects": args.subject,
            "trainer.slots": args.slots, "trainer.check_interval_s": args.check_interval}


def run_args(args: argparse.Namespace) -> int:
    """Run the trainer for flags already parsed by :func:`parser` (``neurogaze trainer`` does)."""
    from services.trainer.core import default_name
    from shared.service import run_service

    return run_service("trainer", run, args, overrides=_overrides,
                       name_of=lambda config: str(config.section("trainer")["name"]) or default_name())


def main(argv: list[str] | None = None) -> int:
    return run_args(parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
