"""A trainer's side of the job hand-out: offers answered on its queryable, claims, jobs run on slots.

The catalog owner's dispatcher (:class:`services.catalog.registry.RegistryOwner`) offers each queued
job to one trainer at a time by a query to ``neurogaze/<site>/@svc/<trainer>/job``
(:func:`shared.keys.trainer_job`) with ``{"job": <the job's row>}``.  :class:`JobOffers` answers:

* ``{"accepted": true, "trainer": <name>}`` once it has claimed the job at the registry
  (:meth:`storage.registry.Registry.claim`, a compare-and-set in the one writer) and started it on
  a thread of its own;
* ``{"accepted": false, "reason": "busy"}`` when all of its ``slots`` run a job;
* ``{"accepted": false, "reason": "taken"}`` when the claim fails (another trainer has it);
* ``{"accepted": false, "reason": "no job in the offer" | "error: ..."}`` for a bad offer or an
  unreachable registry.

Threads and queues (every one bounded):

* offers wait in a Zenoh FIFO channel of :data:`OFFER_CAPACITY` queries, drained by one worker
  thread (never Zenoh's own: claiming is itself a query).  When it is full, Zenoh's delivery of
  further offers waits; the owner's offer then times out (``[registry] offer_timeout_s``) and it
  offers the job to the next trainer, or again later.
* jobs run on at most ``slots`` threads, one per accepted job; there is no queue of jobs: an offer
  beyond the slots is refused as ``busy`` and the job stays queued at the owner.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from typing import Any

from shared import keys

__all__ = ["OFFER_CAPACITY", "JobOffers"]

#: Offers waiting for the worker (a Zenoh FIFO channel; full: Zenoh's delivery waits).
OFFER_CAPACITY = 64


class JobOffers:
    """Answers job offers for the trainer ``name`` and runs the jobs it accepts (module docstring).

    Parameters
    ----------
    session
        An open Zenoh session (the trainer's).
    site
        The site whose ``@svc/<name>/job`` key it serves.
    name
        The trainer's service name (``trainer`` or ``trainer-<suffix>``).
    registry
        What claims and ends jobs: :class:`storage.registry.Registry` (in-process) or
        :class:`storage.registry.client.RegistryClient`.
    run_job
        ``run_job(job) -> ended job``: runs a claimed job to its end (``TrainerCore.run_job``).
    slots
        Jobs run at once.
    stats
        A :class:`shared.service.ServiceStats` for the counters ``jobs_accepted``, ``jobs_refused_busy``,
        ``jobs_taken_elsewhere``, ``jobs_done``, ``jobs_failed``, ``jobs_promoted`` (None: not counted).
    log
        A ``logging.Logger`` (None: silent).
    """

    def __init__(self, session: Any, site: str, name: str, registry: Any, run_job: Callable[[Any], Any], *,
                 slots: int = 1, stats: Any = None, log: Any = None) -> None:
        if not keys.is_trainer(name):
            raise ValueError(f"a trainer's name is 'trainer' or 'trainer-<suffix>', got {name!r}")
        if slots < 1:
            raise ValueError(f"a trainer needs at least one slot, got {slots}")
        self.session = session
        self.site = keys.check_site(site)
        self.name = name
        self.registry = registry
        self.run_job = run_job
        self.slots = int(slots)
        self.stats = stats
        self.log = log
        self._running: dict[str, threading.Thread] = {}
        self._lock = threading.Lock()
        self._queryable: Any = None
        self._worker: threading.Thread | None = None

    # --- life cycle ---------------------------------------------------------------------------------

    def start(self) -> JobOffers:
        """Declare the queryable and start the worker that answers offers."""
        import zenoh

        if self._queryable is None:
            self._queryable = self.session.declare_queryable(keys.trainer_job(self.site, self.name),
                                                             zenoh.handlers.FifoChannel(OFFER_CAPACITY))
            self._worker = threading.Thread(target=self._serve, name="trainer offers", daemon=True)
            self._worker.start()
        return self

    def running(self) -> list[str]:
        """Ids of the jobs running now."""
        with self._lock:
            return sorted(self._running)

    def wait_idle(self, timeout: float) -> bool:
        """Wait until no job runs; False if one still does after ``timeout`` seconds."""
        with self._lock:
            threads = list(self._running.values())
        for t in threads:
            t.join(timeout)
        return not self.running()

    def stop(self, reason: str | None = None) -> list[str]:
        """Stop answering offers, and fail the jobs still running (with ``reason``); returns their ids.

        The jobs' threads are left to end on their own: their ``finish`` is then refused (the job is
        already failed), which they log.
        """
        if self._queryable is not None:
            try:
                self._queryable.undeclare()
            except Exception:  # already gone with the session
                pass
        if self._worker is not None:
            self._worker.join(5.0)
        left = self.running()
        why = reason or f"trainer {self.name} stopped while running the job"
        for job_id in left:
            try:
                self.registry.finish(job_id, "failed", trainer=self.name, error=why)
            except Exception:  # the owner out of reach: its liveliness watch fails the job
                pass
        return left

    # --- offers -------------------------------------------------------------------------------------

    def _serve(self) -> None:
        channel = self._queryable.handler
        while True:
            try:
                query = channel.recv()
            except Exception:  # undeclared: the trainer is stopping
                return
            try:
                self.answer(query)
            finally:
                query.drop()

    def answer(self, query: Any) -> dict[str, Any]:
        """Answer one offer (a Zenoh query); returns what was replied."""
        import zenoh

        payload = query.payload.to_bytes() if query.payload is not None else b""
        out = self.decide(payload)
        try:
            query.reply(str(query.key_expr), json.dumps(out).encode(), encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # the owner gave up waiting: a job it was told nothing of still runs
            self._warn("offer reply failed", error=str(exc))
        return out

    def decide(self, payload: bytes) -> dict[str, Any]:
        """The answer to an offer's payload: claim and start the job if a slot is free."""
        try:
            offer = json.loads(payload) if payload.strip() else {}
            job_id = str(((offer.get("job") if isinstance(offer, dict) else None) or {}).get("job_id") or "")
            if not job_id:
                return {"accepted": False, "reason": "no job in the offer"}
            with self._lock:
                busy = len(self._running) >= self.slots
            if busy:
                self._count("jobs_refused_busy")
                return {"accepted": False, "reason": "busy"}
            job = self.registry.claim(job_id, self.name)
            if job is None:
                self._count("jobs_taken_elsewhere")
                return {"accepted": False, "reason": "taken"}
            thread = threading.Thread(target=self._work, args=(job,), name=f"job {job_id}", daemon=True)
            with self._lock:
                self._running[job_id] = thread
            thread.start()
            self._count("jobs_accepted")
            if self.log is not None:
                self.log.info("job accepted", extra={"job": job_id, "subject": job.subject, "inputs": job.inputs,
                                                     "trigger": job.trigger_kind})
            return {"accepted": True, "trainer": self.name}
        except Exception as exc:  # a bad offer or an unreachable owner: refuse, and keep serving
            self._warn("offer refused", error=str(exc))
            return {"accepted": False, "reason": f"error: {exc}"}

    def _work(self, job: Any) -> None:
        try:
            ended = self.run_job(job)
            self._count("jobs_done" if ended.state == "done" else "jobs_failed")
            if ended.outcome == "promoted":
                self._count("jobs_promoted")
            if self.log is not None:
                self.log.info("job ended", extra={"job": job.job_id, "state": ended.state, "outcome": ended.outcome,
                                                  "candidate": ended.candidate_version, "error": ended.error,
                                                  "seconds": ended.seconds})
        except Exception as exc:  # the owner unreachable at the end: its liveliness watch fails the job
            self._count("jobs_failed")
            if self.log is not None:
                self.log.error("job could not be ended", extra={"job": job.job_id, "error": str(exc)})
        finally:
            with self._lock:
                self._running.pop(job.job_id, None)

    def _count(self, name: str) -> None:
        if self.stats is not None:
            self.stats.count(name)

    def _warn(self, message: str, **extra: Any) -> None:
        if self.log is not None:
            self.log.warning(message, extra=extra)
