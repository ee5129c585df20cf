"""The registry on the bus: the catalog owner answers registry requests, hands jobs to trainers, and is
the one answer to ``model/current``.

DuckDB lets one process write the catalog, so the registry's owner is the catalog owner (this
service): :class:`RegistryOwner` attaches to its service.  Everyone else (trainers on any host,
``neurogaze retrain``, ``neurogaze models ...``) goes through :class:`storage.registry.client.RegistryClient`.

Keys (site ``lab1``; every one spelled in :mod:`shared.keys`)::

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
mid-session asks, :func:`shared.live.models.fetch_current_model`) it answers, while a live session has
announced a model of its own, that model (the session's announcement, kept by :class:`SiteModelState`);
otherwise the current model of the site's active subject (the subject of the latest ``SESSION_START``
seen, else of the latest promotion).  A session stays silent on ``model/current`` while this service's
liveliness token is present (:class:`shared.live.current_model.CurrentModelFallback`), so there is one
answer; when it starts, the owner first asks ``model/current`` once, so that an owner (re)started
mid-session learns the live session's model from the session before it takes over.

A promotion is announced on ``model/announce`` when the site has no active subject yet or its active
subject is the model's, so a decoder never swaps to another person's model.

Threads and queues: registry requests wait in a bounded Zenoh FIFO (:data:`REQUEST_CAPACITY`; when
full, Zenoh's delivery waits: a request is never dropped) served by one thread, so the single writer
serialises them; the dispatcher is one thread woken by an event (no queue).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from shared import keys, messages
from shared.service.bus import message_encoding
from shared.service.discovery import service_from_token
from storage.lake import LakeError
from storage.registry import Job, ModelEntry, Registry, RegistryError, model_announcement
from storage.registry.client import ERRORS

__all__ = ["REQUEST_CAPACITY", "SiteModelState", "RegistryOwner", "serve_registry"]

#: Registry requests waiting to be served (a Zenoh FIFO channel; full: Zenoh's delivery waits).
REQUEST_CAPACITY = 256
_JSON = zenoh.Encoding.APPLICATION_JSON


@dataclass
class SiteModelState:
    """What the owner knows of the site's live session, to answer ``model/current`` and to decide
    whether a promotion is announced (see the module docstring).  Pure state, no bus.

    Attributes
    ----------
    active_subject
        The subject of the latest ``SESSION_START`` (else of the latest promotion).
    live_session
        The session between its ``SESSION_START`` and ``SESSION_END`` ("" when none).
    session_model
        The :class:`ModelAnnouncement` the live session published, once it has.
    """

    active_subject: str = ""
    live_session: str = ""
    session_model: Any = None
    # The latest announcement of someone else's: a session's announcement may be delivered just
    # before its SESSION_START (two keys, two delivery threads).
    _last_foreign: Any = None

    def on_event(self, kind: int, session_id: str, subject: str) -> None:
        E = messages.EventKind
        if kind == E.SESSION_START:
            self.live_session = session_id
            last = self._last_foreign
            self.session_model = last if last is not None and last.header.session_id == session_id else None
            if subject:
                self.active_subject = subject
        elif kind == E.SESSION_END and session_id == self.live_session:
            self.live_session, self.session_model = "", None

    def on_announcement(self, msg: Any, own: bool) -> None:
        """An announcement seen on ``model/announce`` (``own``: one of this owner's promotions)."""
        if own:
            return
        self._last_foreign = msg
        if self.live_session and msg.header.session_id == self.live_session:
            self.session_model = msg

    def on_session_answer(self, msg: Any) -> None:
        """A live session's reply to ``model/current`` (asked once at start): adopt its session."""
        session_id = msg.header.session_id
        if session_id and not self.live_session:
            self.live_session, self.session_model = session_id, msg
            if msg.subject:
                self.active_subject = msg.subject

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
        self._adopt_live_session(session)
        self._requests = session.declare_queryable(keys.catalog_registry(self.site), zenoh.handlers.FifoChannel(REQUEST_CAPACITY))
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
            self.state.on_announcement(msg, msg.header.publisher_id in self._own_publisher_ids)

    def _adopt_live_session(self, session: zenoh.Session) -> None:
        """Before this owner answers ``model/current`` itself, ask it once: a live session answers while no
        owner's token is up, so an owner (re)started mid-session learns the session's model."""
        try:
            for reply in session.get(keys.model_current(self.site), timeout=2.0):
                if reply.ok is None:
                    continue
                try:
                    msg = messages.decode(messages.ModelAnnouncement, reply.ok.payload.to_bytes())
                except messages.MessageError:
                    continue
                if msg.header.session_id:
                    with self._state_lock:
                        self.state.on_session_answer(msg)
                    self.service.log.info("live session's model adopted", extra={
                        "session_id": msg.header.session_id, "model": msg.model_version})
                    return
        except Exception as exc:  # no route yet: the session's next events tell us
            self.service.log.warning("model/current not asked at start", extra={"error": str(exc)})

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = service_from_token(self.site, str(sample.key_expr))
        if name is None or not keys.is_trainer(name):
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
                    session_model, subject = self.state.session_model, self.state.active_subject
                if session_model is not None:  # the live session's own model
                    query.reply(keys.model_current(self.site), messages.encode(session_model),
                                encoding=message_encoding(messages.ModelAnnouncement))
                    self.service.stats.count("current_model_answers")
                    return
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
        key = keys.catalog_registry(self.site)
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
            kind = type(exc).__name__ if type(exc).__name__ in ERRORS else "CatalogError"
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
            session.put(keys.job_updates(self.site, job.job_id), json.dumps(job.to_dict()).encode(), encoding=_JSON)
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
        for reply in session.get(keys.trainer_job(self.site, trainer), payload=payload, encoding=_JSON,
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
