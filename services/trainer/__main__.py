"""``python -m services.trainer`` / ``neurogaze trainer``: retraining jobs from the lake.

A thin shell around :class:`services.trainer.core.TrainerCore`::

    neurogaze trainer --lake DIR [--name trainer-gpu1] [--schedule "0 3 * * 1"] [--subject B ...]

It reaches the registry through the catalog owner (``neurogaze lake serve``, the catalog's one
writer) and reads the session files from the lake root directly (the same folder, or the same share,
as the owner's).  Every ``[trainer] check_interval_s`` it checks the schedule and drift and submits
the jobs they call for (several trainers noticing the same slot or drift submit one job between them).

Jobs reach a trainer only as offers from the owner's dispatcher, a query to this trainer's queryable
``neurogaze/<site>/@svc/<name>/job``, answered by :class:`services.trainer.jobs.JobOffers`: with a
free slot (``[trainer] slots``) the trainer claims the job at the registry and, if the claim
succeeds, answers ``{"accepted": true}`` and runs it on a thread of its own; otherwise it answers
``{"accepted": false, "reason": "busy" | "taken"}``.  Stopping (SIGINT/SIGTERM) fails the jobs still
running, with that reason.

Health counters: ``jobs_accepted``, ``jobs_refused_busy``, ``jobs_taken_elsewhere``, ``jobs_done``,
``jobs_failed``, ``jobs_promoted``, ``jobs_submitted``, ``checks``.
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

from shared.service.config import add_config_arguments

if TYPE_CHECKING:
    from shared.service import Service

__all__ = ["parser", "run", "run_args", "main"]


def run(svc: Service, args: argparse.Namespace) -> int:
    """The trainer's body: serve offers, check schedule and drift, run jobs, until stopped."""
    from services.trainer.core import TrainerCore, TrainerOptions
    from services.trainer.jobs import JobOffers
    from shared import keys
    from storage.lake import LakeError, lake_from_section
    from storage.registry.client import RegistryClient

    cfg = svc.config.section("trainer")
    if not keys.is_trainer(svc.name):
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
    offers = JobOffers(session, svc.site, svc.name, client, core.run_job, slots=slots, stats=svc.stats,
                       log=svc.log).start()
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
    offers.stop(f"trainer {svc.name} stopped while running the job")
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
