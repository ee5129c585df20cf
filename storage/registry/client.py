"""The registry on the bus: the catalog owner answers registry requests, hands jobs to trainers, and
serves and announces each subject's current model.

DuckDB lets one process write the catalog, so the registry's owner is the catalog owner
(``neurogaze lake serve``): :class:`RegistryOwner` attaches to its service.  Everyone else (trainers
on any host, ``neurogaze retrain``, ``neurogaze models ...``) goes through :class:`RegistryClient`.

Keys (site ``lab1``)::

    neurogaze/lab1/@svc/catalog/registry        queryable: {"op": "...", ...} -> JSON (ops below)
    neurogaze/lab1/@svc/catalog/jobs/<job_id>   put: a job's row (JSON) each time its state changes
    neurogaze/lab1/model/current[?subject=B;inputs=eeg]   queryable: the current model (ModelAnnouncement)
    neurogaze/lab1/model/announce               published on each promotion: decoders hot-swap
    neurogaze/lab1/@svc/<trainer>/job           each trainer's queryable: a job offered to it

Handing out jobs goes through Zenoh itself: trainers are the live services whose names start with
``trainer`` (their liveliness tokens), and the owner's dispatcher offers each queued job to one trainer
at a time (least recently offered first) by a query to that trainer's ``job`` queryable.  A trainer with
a free slot claims the job (:meth:`storage.registry.Registry.claim`, a compare-and-set in this one
writer) before it says yes, so a job runs once however it is offered.  A trainer whose token goes away
has its running jobs failed; a job no trainer can take stays queued and is offered again when a trainer
finishes one, appears, or every ``retry_s``.

``model/current``: with ``subject`` (and optionally ``inputs``, default ``eeg``) it answers that
subject's current model.  Without parameters (how a decoder or preprocessing service restarted
mid-session asks, :func:`shared.live.models.fetch_current_model`) it answers the current model of the
site's active subject (the subject of the latest ``SESSION_START`` seen, else of the latest
promotion), except while a live session has announced a model of its own: then the session answers.
A promotion is announced on ``model/announce`` when the site has no active subject yet or its active
subject is the model's, so a decoder never swaps to another person's model.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from shared import keys, messages
from shared.service.bus import message_encoding
from shared.service.discovery import service_from_token, wait_for_service
from storage.catalog import CatalogError, CatalogLocked, QueryResult, ReadOnlyError
from storage.lake import LakeError
from storage.owner import OWNER_SERVICE, CatalogClient
from storage.registry import (
    Job,
    ModelEntry,
    Promotion,
    PromotionConflict,
    Registry,
    RegistryError,
    model_announcement,
)

__all__ = [
    "TRAINER_PREFIX",
    "registry_key",
    "job_updates_key",
    "trainer_job_key",
    "is_trainer",
    "SiteModelState",
    "RegistryOwner",
    "RegistryClient",
    "serve_registry",
]

TRAINER_PREFIX = "trainer"
_TRAINER_NAME = re.compile(r"^trainer([-_.][A-Za-z0-9_.\-]+)?$")
_JSON = zenoh.Encoding.APPLICATION_JSON
_ERRORS: dict[str, type[CatalogError]] = {
    "PromotionConflict": PromotionConflict, "RegistryError": RegistryError, "ReadOnlyError": ReadOnlyError,
    "CatalogLocked": CatalogLocked, "CatalogError": CatalogError,
}


def registry_key(site: str) -> str:
    """``neurogaze/<site>/@svc/catalog/registry``."""
    return f"{keys.service_root(site, OWNER_SERVICE)}/registry"


def job_updates_key(site: str, job_id: str = "*") -> str:
    """``neurogaze/<site>/@svc/catalog/jobs/<job_id>`` (``*``: every job)."""
    return f"{keys.service_root(site, OWNER_SERVICE)}/jobs/{job_id}"


def trainer_job_key(site: str, trainer: str) -> str:
    """``neurogaze/<site>/@svc/<trainer>/job``: where a job is offered to one trainer."""
    return f"{keys.service_root(site, trainer)}/job"


def is_trainer(service: str) -> bool:
    """Whether a service name is a trainer's (``trainer`` or ``trainer-<suffix>``)."""
    return bool(_TRAINER_NAME.match(service))


@dataclass
class SiteModelState:
    """What the owner knows of the site's live sessions, to answer ``model/current`` and to decide
    whether a promotion is announced (see the module docstring).  Pure state, no bus."""

    active_subject: str = ""
    live_session: str = ""
    session_announced: bool = False

    def on_event(self, kind: int, session_id: str, subject: str) -> None:
        E = messages.EventKind
        if kind == E.SESSION_START:
            self.live_session, self.session_announced = session_id, False
            if subject:
                self.active_subject = subject
        elif kind == E.SESSION_END and session_id == self.live_session:
            self.live_session, self.session_announced = "", False

    def on_announcement(self, session_id: str, own: bool) -> None:
        if not own and self.live_session and session_id == self.live_session:
            self.session_announced = True

    def answers_unparametrised(self) -> bool:
        """False while a live session serves the model it announced itself."""
        return not (self.live_session and self.session_announced)

    def announces_for(self, subject: str) -> bool:
        return not self.active_subject or self.active_subject == subject


def _decode_request(payload: Any) -> dict[str, Any]:
    text = payload.to_bytes() if payload is not None else b""
    if not text.strip():
        raise RegistryError("expected a JSON object {'op': ...} as the request, got nothing")
    try:
        data = json.loads(text)
    except ValueError:
        raise RegistryError(f"expected a JSON object as the request, got {text[:60]!r}") from None
    if not isinstance(data, dict) or not isinstance(data.get("op"), str):
        raise RegistryError("expected a JSON object with an 'op' string as the request")
    return data


class RegistryOwner:
    """Serves a writable :class:`Registry` on the catalog owner's service (see the module docstring).

    Parameters
    ----------
    service
        The started catalog owner service.
    registry
        The registry over the owner's catalog.
    announce
        Publish promotions on ``model/announce``.
    dispatch
        Offer queued jobs to trainers.
    retry_s
        Seconds between offers of jobs no trainer took.
    offer_timeout_s
        Seconds to wait for a trainer's answer to an offer.
    """

    def __init__(self, service: Any, registry: Registry, *, announce: bool = True, dispatch: bool = True,
                 retry_s: float = 5.0, offer_timeout_s: float = 10.0) -> None:
        self.service = service
        self.registry = registry
        self.site = service.site
        self.announce = announce
        self.retry_s = float(retry_s)
        self.offer_timeout_s = float(offer_timeout_s)
        self.state = SiteModelState()
        self._state_lock = threading.Lock()
        self._trainers: dict[str, float] = {}  # live trainer -> when it was last offered a job
        self._trainers_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._own_publisher_ids: set[int] = set()
        session = service.session
        assert session is not None
        restored = registry.sync_from_files()
        if restored["models"] or restored["promotions"]:
            service.log.info("registry restored from the model files", extra=restored)
        latest = registry.latest_promotion()
        if latest is not None:
            self.state.active_subject = latest.subject
        self._announce = service.publisher(keys.model_announce(self.site), messages.ModelAnnouncement)
        self._own_publisher_ids.add(self._announce.publisher_id)
        service.subscribe(keys.session_events(self.site), messages.SessionEvent, self._on_event)
        service.subscribe(keys.model_announce(self.site), messages.ModelAnnouncement, self._on_announcement)
        self._requests = session.declare_queryable(registry_key(self.site), zenoh.handlers.FifoChannel(256))
        self._current = session.declare_queryable(keys.model_current(self.site), self._on_current)
        self._liveliness = session.liveliness().declare_subscriber(keys.all_services_alive(self.site), self._on_token,
                                                                   history=True)
        self._threads = [threading.Thread(target=self._serve, name="registry requests", daemon=True)]
        if dispatch:
            self._threads.append(threading.Thread(target=self._dispatch_loop, name="registry dispatcher", daemon=True))
        for t in self._threads:
            t.start()

    # --- site state ---------------------------------------------------------------------------------

    def _on_event(self, msg: Any) -> None:
        with self._state_lock:
            self.state.on_event(msg.kind, msg.header.session_id, msg.subject)

    def _on_announcement(self, msg: Any) -> None:
        with self._state_lock:
            self.state.on_announcement(msg.header.session_id, msg.header.publisher_id in self._own_publisher_ids)

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = service_from_token(self.site, str(sample.key_expr))
        if name is None or not is_trainer(name):
            return
        if sample.kind == zenoh.SampleKind.PUT:
            with self._trainers_lock:
                self._trainers.setdefault(name, 0.0)
            self._wake.set()
            return
        with self._trainers_lock:
            self._trainers.pop(name, None)
        try:
            failed = self.registry.fail_running(name, f"trainer {name} went away (its liveliness token is gone) "
                                                      "while running the job")
        except Exception:  # the catalog closing under us at shutdown
            return
        for job_id in failed:
            self.service.log.warning("job failed: its trainer went away", extra={"job": job_id, "trainer": name})
            self._publish_job(self.registry.job(job_id))
        self._wake.set()

    def trainers(self) -> list[str]:
        """The trainers whose liveliness tokens are present."""
        with self._trainers_lock:
            return sorted(self._trainers)

    # --- model/current ------------------------------------------------------------------------------

    def _on_current(self, query: zenoh.Query) -> None:
        try:
            params = query.parameters
            subject = params.get("subject") or ""
            inputs = params.get("inputs") or "eeg"
            if not subject:
                with self._state_lock:
                    if not self.state.answers_unparametrised():
                        return
                    subject = self.state.active_subject
                if not subject:
                    latest = self.registry.latest_promotion()
                    if latest is None:
                        return
                    subject, inputs = latest.subject, latest.inputs
            entry = self.registry.current(subject, inputs)
            if entry is None:
                return
            msg = self._announcement(entry)
            query.reply(keys.model_current(self.site), messages.encode(msg),
                        encoding=message_encoding(messages.ModelAnnouncement))
            self.service.stats.count("current_model_answers")
        except Exception as exc:  # never let one query take the owner down
            self.service.log.error("model/current reply failed", extra={"error": str(exc)})

    def _announcement(self, entry: ModelEntry) -> Any:
        payload = self.registry.model_bytes(entry.model_version)
        trained_on = entry.training_sessions[-1] if entry.training_sessions else ""
        return model_announcement(payload, subject=entry.subject, trained_on_session=trained_on)

    # --- requests -----------------------------------------------------------------------------------

    def _serve(self) -> None:
        channel = self._requests.handler
        while True:
            try:
                query = channel.recv()
            except Exception:  # the queryable was undeclared: stop
                return
            self._answer(query)

    def _answer(self, query: zenoh.Query) -> None:
        key = registry_key(self.site)
        try:
            request = _decode_request(query.payload)
            op = request["op"]
            handler = self._ops().get(op)
            if handler is None:
                raise RegistryError(f"unknown registry op {op!r}; expected one of {', '.join(sorted(self._ops()))}")
            result = handler(request)
            query.reply(key, json.dumps(result).encode(), encoding=_JSON)
            self.service.stats.count("registry_requests")
        except LakeError as exc:
            kind = type(exc).__name__ if type(exc).__name__ in _ERRORS else "CatalogError"
            self.service.stats.count("registry_refused")
            query.reply_err(json.dumps({"error": str(exc), "kind": kind}).encode(), encoding=_JSON)
        except Exception as exc:  # never let one request take the owner down
            self.service.log.exception("registry request failed")
            query.reply_err(json.dumps({"error": f"internal error: {exc}", "kind": "CatalogError"}).encode(), encoding=_JSON)
        finally:
            query.drop()

    def _ops(self) -> dict[str, Callable[[dict[str, Any]], Any]]:
        r = self.registry
        return {
            "register": lambda q: r.register(
                _need(q, "model", str), subject=_need(q, "subject", str), training_sessions=q.get("training_sessions") or (),
                validation_sessions=q.get("validation_sessions") or (), validation=q.get("validation"),
                hyperparameters=q.get("hyperparameters"), job_id=q.get("job_id"), source=q.get("source") or "manual",
            ).to_dict(),
            "promote": self._op_promote,
            "current": lambda q: self._entry_reply(r.current(_need(q, "subject", str), q.get("inputs") or "eeg"), q),
            "model": lambda q: self._entry_reply(r.model(_need(q, "version", str)), q),
            "models": lambda q: [e.to_dict() for e in r.models(q.get("subject"), q.get("inputs"))],
            "promotions": lambda q: [p.to_dict() for p in r.promotions(q.get("subject"))],
            "submit": self._op_submit,
            "retrain": lambda q: self._op_submit({**q, "trigger": q.get("trigger") or "request"}),
            "claim": self._op_claim,
            "log": lambda q: r.log(_need(q, "job_id", str), _need(q, "message", str), q.get("level") or "info"),
            "finish": self._op_finish,
            "job": lambda q: {"job": r.job(_need(q, "job_id", str)).to_dict(),
                              "log": r.job_log(q["job_id"]) if q.get("with_log") else None},
            "jobs": lambda q: [j.to_dict() for j in r.jobs(q.get("subject"), q.get("state"), int(q.get("limit") or 50))],
            "record_scores": lambda q: r.record_scores(q.get("rows") or [], role=_need(q, "role", str), job_id=q.get("job_id")),
            "status": lambda q: {"trainers": self.trainers(), "queued": len(r.queued_jobs()),
                                 "current": [list(c) for c in r.currents()], "active_subject": self.state.active_subject},
        }

    def _entry_reply(self, entry: ModelEntry | None, q: dict[str, Any]) -> dict[str, Any]:
        if entry is None:
            return {"entry": None}
        out: dict[str, Any] = {"entry": entry.to_dict()}
        if q.get("with_model"):
            out["model"] = self.registry.model_bytes(entry.model_version).decode()
        return out

    def _op_promote(self, q: dict[str, Any]) -> dict[str, Any]:
        kwargs: dict[str, Any] = {}
        if "expected_current" in q:
            kwargs["expected_current"] = q["expected_current"]
        promotion = self.registry.promote(_need(q, "version", str), reason=q.get("reason") or "promoted by request",
                                          job_id=q.get("job_id"), **kwargs)
        announced = False
        if promotion.changed:
            entry = self.registry.model(promotion.model_version)
            with self._state_lock:
                allowed = self.state.announces_for(entry.subject)
            self.service.log.info("promoted", extra={"model": entry.model_version, "subject": entry.subject,
                                                     "inputs": entry.inputs, "previous": promotion.previous_version,
                                                     "reason": promotion.reason})
            if self.announce and allowed:
                self._announce.put(self._announcement(entry))
                announced = True
        return {**promotion.to_dict(), "announced": announced}

    def _op_submit(self, q: dict[str, Any]) -> dict[str, Any]:
        job, created = self.registry.submit(
            _need(q, "subject", str), q.get("inputs") or "eeg", _need(q, "trigger", str), q.get("reason") or "",
            requested_by=q.get("requested_by") or "unknown", dedupe_key=q.get("dedupe_key"), parameters=q.get("parameters"),
        )
        if created:
            self.service.log.info("job queued", extra={"job": job.job_id, "subject": job.subject, "inputs": job.inputs,
                                                       "trigger": job.trigger_kind, "reason": job.reason})
            self._publish_job(job)
            self._wake.set()
        return {"job": job.to_dict(), "created": created}

    def _op_claim(self, q: dict[str, Any]) -> dict[str, Any]:
        job = self.registry.claim(_need(q, "job_id", str), _need(q, "trainer", str))
        if job is not None:
            self._publish_job(job)
        return {"job": None if job is None else job.to_dict()}

    def _op_finish(self, q: dict[str, Any]) -> dict[str, Any]:
        fields = {k: q[k] for k in ("trainer", "outcome", "error", "candidate_version", "current_version", "current_cc",
                                    "candidate_cc", "training_sessions", "holdout_sessions", "detail") if k in q}
        job = self.registry.finish(_need(q, "job_id", str), _need(q, "state", str), **fields)
        self.service.log.info("job ended", extra={"job": job.job_id, "state": job.state, "outcome": job.outcome,
                                                  "trainer": job.trainer, "seconds": job.seconds, "error": job.error})
        self._publish_job(job)
        self._wake.set()  # a trainer is free again
        return job.to_dict()

    def _publish_job(self, job: Job) -> None:
        session = self.service.session
        if session is None:
            return
        try:
            session.put(job_updates_key(self.site, job.job_id), json.dumps(job.to_dict()).encode(), encoding=_JSON)
        except Exception as exc:  # an update is a convenience: the job's row is the truth
            self.service.log.warning("job update not published", extra={"job": job.job_id, "error": str(exc)})

    # --- dispatch -----------------------------------------------------------------------------------

    def _dispatch_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.retry_s)
            self._wake.clear()
            if self._stop.is_set():
                return
            try:
                self.dispatch_once()
            except Exception as exc:  # the bus or the catalog closing: try again later
                if not self._stop.is_set():
                    self.service.log.warning("dispatch failed", extra={"error": str(exc)})

    def dispatch_once(self) -> int:
        """Offer each queued job, oldest first, to the live trainers; returns how many were taken."""
        taken = 0
        for job in self.registry.queued_jobs():
            if self._stop.is_set():
                break
            with self._trainers_lock:
                order = sorted(self._trainers, key=lambda name: (self._trainers[name], name))
            if not order:
                break
            for trainer in order:
                with self._trainers_lock:
                    if trainer in self._trainers:
                        self._trainers[trainer] = time.monotonic()
                answer = self._offer(trainer, job)
                if answer.get("accepted"):
                    taken += 1
                    self.service.log.info("job handed out", extra={"job": job.job_id, "trainer": trainer})
                    break
                if answer.get("reason") == "taken":
                    break  # claimed meanwhile (a second offer of the same job): nothing left to hand out
            else:
                break  # every trainer is busy: later jobs would be refused too
        return taken

    def _offer(self, trainer: str, job: Job) -> dict[str, Any]:
        session = self.service.session
        if session is None:
            return {}
        payload = json.dumps({"job": job.to_dict()}).encode()
        for reply in session.get(trainer_job_key(self.site, trainer), payload=payload, encoding=_JSON,
                                 timeout=self.offer_timeout_s):
            if reply.ok is not None:
                try:
                    return json.loads(reply.ok.payload.to_bytes())
                except ValueError:
                    return {}
        return {}

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        for entity in (self._liveliness, self._current, self._requests):
            try:
                entity.undeclare()
            except Exception:
                pass
        for t in self._threads:
            t.join(5.0)


def serve_registry(service: Any, catalog: Any, lake: Any) -> RegistryOwner:
    """The registry owner on the catalog owner's ``service`` (settings from its ``[registry]`` section)."""
    cfg = service.config.section("registry")
    return RegistryOwner(service, Registry(catalog, lake), announce=bool(cfg["announce"]), dispatch=bool(cfg["dispatch"]),
                         retry_s=float(cfg["retry_s"]), offer_timeout_s=float(cfg["offer_timeout_s"]))


def _need(q: dict[str, Any], name: str, kind: type) -> Any:
    value = q.get(name)
    if not isinstance(value, kind) or (kind is str and not value):
        raise RegistryError(f"registry request {q.get('op')!r} needs {name!r} ({kind.__name__}), got {value!r}")
    return value


class RegistryClient:
    """The registry of site ``site`` through its owner, with the methods of :class:`Registry`.

    Parameters
    ----------
    session
        An open Zenoh session.
    site
        The owner's site.
    timeout
        Seconds to wait for each reply.
    """

    def __init__(self, session: zenoh.Session, site: str, *, timeout: float = 30.0) -> None:
        self.session = session
        self.site = keys.check_site(site)
        self.timeout = timeout
        self.catalog = CatalogClient(session, site, timeout=timeout)

    def wait(self, timeout: float) -> bool:
        """True once the owner's liveliness token is seen, False after ``timeout`` seconds."""
        try:
            wait_for_service(self.session, self.site, OWNER_SERVICE, timeout)
        except TimeoutError:
            return False
        return True

    def call(self, op: str, **fields: Any) -> Any:
        """One registry request; the owner's refusal is raised as the same exception class."""
        key = registry_key(self.site)
        problems = []
        payload = json.dumps({"op": op, **fields}).encode()
        for reply in self.session.get(key, payload=payload, encoding=_JSON, timeout=self.timeout):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
            raw = reply.err.payload.to_bytes() if reply.err is not None else b""
            try:
                err = json.loads(raw)
            except ValueError:
                problems.append(raw.decode(errors="replace"))
                continue
            raise _ERRORS.get(err.get("kind", ""), CatalogError)(err.get("error", "unknown error"))
        detail = "; ".join(problems) or "no reply"
        raise RegistryError(f"the registry (catalog owner) on site {self.site!r} did not answer {op!r} on {key} "
                            f"within {self.timeout:g} s: {detail}")

    # The same methods as Registry, so a trainer runs against either.

    def sql(self, sql: str, params: list[Any] | None = None, *, max_rows: int | None = None) -> QueryResult:
        return self.catalog.sql(sql, params, max_rows=max_rows)

    def register(self, model_json: bytes | str, *, subject: str, **fields: Any) -> ModelEntry:
        text = model_json.decode() if isinstance(model_json, bytes) else model_json
        fields = {k: (list(v) if isinstance(v, tuple) else v) for k, v in fields.items()}
        return ModelEntry.from_dict(self.call("register", model=text, subject=subject, **fields))

    def promote(self, version: str, *, reason: str, job_id: str | None = None,
                expected_current: str | None | object = ...) -> Promotion:
        fields: dict[str, Any] = {"version": version, "reason": reason, "job_id": job_id}
        if expected_current is not ...:
            fields["expected_current"] = expected_current
        return Promotion.from_dict(self.call("promote", **fields))

    def current(self, subject: str, inputs: str = "eeg") -> ModelEntry | None:
        entry = self.call("current", subject=subject, inputs=inputs)["entry"]
        return None if entry is None else ModelEntry.from_dict(entry)

    def model(self, version: str) -> ModelEntry:
        return ModelEntry.from_dict(self.call("model", version=version)["entry"])

    def model_bytes(self, version: str) -> bytes:
        return self.call("model", version=version, with_model=True)["model"].encode()

    def models(self, subject: str | None = None, inputs: str | None = None) -> list[ModelEntry]:
        return [ModelEntry.from_dict(e) for e in self.call("models", subject=subject, inputs=inputs)]

    def currents(self) -> list[tuple[str, str, str]]:
        return [tuple(c) for c in self.call("status")["current"]]  # type: ignore[misc]

    def promotions(self, subject: str | None = None) -> list[Promotion]:
        return [Promotion.from_dict(p) for p in self.call("promotions", subject=subject)]

    def submit(self, subject: str, inputs: str, trigger: str, reason: str, *, requested_by: str,
               dedupe_key: str | None = None, parameters: dict[str, Any] | None = None) -> tuple[Job, bool]:
        out = self.call("submit", subject=subject, inputs=inputs, trigger=trigger, reason=reason, requested_by=requested_by,
                        dedupe_key=dedupe_key, parameters=parameters)
        return Job.from_dict(out["job"]), bool(out["created"])

    def claim(self, job_id: str, trainer: str) -> Job | None:
        job = self.call("claim", job_id=job_id, trainer=trainer)["job"]
        return None if job is None else Job.from_dict(job)

    def log(self, job_id: str, message: str, level: str = "info") -> None:
        self.call("log", job_id=job_id, message=message, level=level)

    def finish(self, job_id: str, state: str, **fields: Any) -> Job:
        fields = {k: (list(v) if isinstance(v, tuple) else v) for k, v in fields.items() if v is not ...}
        return Job.from_dict(self.call("finish", job_id=job_id, state=state, **fields))

    def job(self, job_id: str) -> Job:
        return Job.from_dict(self.call("job", job_id=job_id)["job"])

    def job_log(self, job_id: str) -> list[dict[str, Any]]:
        return self.call("job", job_id=job_id, with_log=True)["log"]

    def jobs(self, subject: str | None = None, state: str | None = None, limit: int = 50) -> list[Job]:
        return [Job.from_dict(j) for j in self.call("jobs", subject=subject, state=state, limit=limit)]

    def record_scores(self, rows: list[dict[str, Any]], *, role: str, job_id: str | None = None) -> int:
        return int(self.call("record_scores", rows=list(rows), role=role, job_id=job_id))

    def status(self) -> dict[str, Any]:
        return self.call("status")

    def wait_job(self, job_id: str, timeout: float) -> Job:
        """Wait until ``job_id`` is done or failed (woken by its updates; its row is read on each).

        Raises
        ------
        TimeoutError
            If it has not ended after ``timeout`` seconds (the last state is in the message).
        """
        changed = threading.Event()
        sub = self.session.declare_subscriber(job_updates_key(self.site, job_id), lambda _s: changed.set())
        try:
            deadline = time.monotonic() + timeout
            while True:
                job = self.job(job_id)
                if job.finished:
                    return job
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"job {job_id} is still {job.state} after {timeout:g} s")
                # Woken by the owner's update; the periodic read covers an update sent before we listened.
                changed.wait(min(left, 0.5))
                changed.clear()
        finally:
            sub.undeclare()
