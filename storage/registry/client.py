"""The registry's client: the methods of :class:`storage.registry.Registry`, through its owner over Zenoh.

DuckDB lets one process write the catalog, so the registry's owner is the catalog owner
(``services.catalog``, :class:`services.catalog.registry.RegistryOwner`).  Trainers on any host,
``neurogaze retrain`` and ``neurogaze models ...`` reach it with :class:`RegistryClient`: one JSON
request ``{"op": "...", ...}`` per call on ``neurogaze/<site>/@svc/catalog/registry``
(:func:`shared.keys.catalog_registry`), the owner's refusal re-raised as the same exception class;
:meth:`RegistryClient.wait_job` follows a job's updates on ``@svc/catalog/jobs/<job_id>``
(:func:`shared.keys.job_updates`).
"""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import zenoh

from shared import keys
from shared.service.discovery import wait_for_service
from storage.catalog import CatalogError, CatalogLocked, QueryResult, ReadOnlyError
from storage.owner import CatalogClient
from storage.registry.records import Job, ModelEntry, Promotion, PromotionConflict, RegistryError

__all__ = ["ERRORS", "RegistryClient"]

_JSON = zenoh.Encoding.APPLICATION_JSON
#: The exception classes a registry error reply names (``{"error": ..., "kind": ...}``).
ERRORS: dict[str, type[CatalogError]] = {
    "PromotionConflict": PromotionConflict, "RegistryError": RegistryError, "ReadOnlyError": ReadOnlyError,
    "CatalogLocked": CatalogLocked, "CatalogError": CatalogError,
}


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
            wait_for_service(self.session, self.site, keys.CATALOG_SERVICE, timeout)
        except TimeoutError:
            return False
        return True

    def call(self, op: str, **fields: Any) -> Any:
        """One registry request; the owner's refusal is raised as the same exception class."""
        key = keys.catalog_registry(self.site)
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
            raise ERRORS.get(err.get("kind", ""), CatalogError)(err.get("error", "unknown error"))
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
        sub = self.session.declare_subscriber(keys.job_updates(self.site, job_id), lambda _s: changed.set())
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
