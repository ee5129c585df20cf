"""The model registry: every fitted model, which one is current per subject, and the retraining jobs.

Three things live in the catalog (``storage/migrations/0003_registry.sql``), written only by the
process that holds it (the catalog owner, through :mod:`storage.registry_owner`):

``registry_models``
    each model with its version (the first 16 hex digits of its file's SHA-256, as on the bus),
    subject, inputs (EEG or EMG), training sessions, hyper-parameters, validation metrics (CC of
    eq. 27 and RMSE of eq. 26 on held-out sessions) and file.
``registry_promotions``
    the promotions in order; a subject's current model (per inputs) is its latest one
    (view ``registry_current``).
``training_jobs``, ``training_job_log``, ``model_scores``
    retraining jobs (queued -> running -> done | failed, who ran them, when, the outcome), their log
    lines, and scores of models on recorded sessions.

The model files are kept beside the session files: ``<lake>/_models/<subject>/<version>.json`` (the
exact bytes whose hash is the version) with ``<version>.entry.json`` (its registry row), and every
promotion is appended to ``<lake>/_models/promotions.jsonl``.  The catalog is derived data, so a
catalog rebuilt from nothing gets its models and promotions back from these files
(:meth:`Registry.sync_from_files`, run by the owner at start); jobs are history and are not kept
outside the catalog.

Job hand-out is exactly-once by construction: a job leaves ``queued`` only through
:meth:`Registry.claim`, a compare-and-set under the registry's lock in the single writer process,
so two trainers offered the same job cannot both run it.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
import time
import uuid
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from shared.live.models import model_version
from shared.metrics import AXES
from shared.model_file import ModelFileError, loads_model
from storage.catalog import Catalog, CatalogError, QueryResult, ReadOnlyError
from storage.facts import parse_created_ns
from storage.lake import Lake, LakeError, check_name

__all__ = [
    "MODELS_DIR",
    "INPUTS",
    "TRIGGERS",
    "JOB_STATES",
    "OUTCOMES",
    "SCORE_ROLES",
    "RegistryError",
    "PromotionConflict",
    "ModelEntry",
    "Promotion",
    "Job",
    "Registry",
    "mean_metrics",
    "model_announcement",
]

MODELS_DIR = "_models"  # a subject folder starts with a letter or digit, so this never collides
PROMOTIONS_FILE = "promotions.jsonl"
INPUTS = ("eeg", "emg")
TRIGGERS = ("schedule", "drift", "request")
JOB_STATES = ("queued", "running", "done", "failed")
ACTIVE_STATES = ("queued", "running")
OUTCOMES = ("promoted", "refused", "unchanged", "superseded")
SCORE_ROLES = ("candidate", "current", "monitor")


class RegistryError(CatalogError):
    """A registry request that cannot be done (unknown model or job, wrong state), said in one line."""


class PromotionConflict(RegistryError):
    """The current model changed while a job ran: its comparison no longer holds."""


def _check_inputs(inputs: str) -> str:
    if inputs not in INPUTS:
        raise RegistryError(f"inputs must be one of {', '.join(INPUTS)}, got {inputs!r}")
    return inputs


def _check_subject(subject: str) -> str:
    try:
        return check_name(subject, "subject")
    except LakeError as exc:
        raise RegistryError(str(exc)) from None


def mean_metrics(metrics: Sequence[dict[str, dict[str, float]]]) -> dict[str, Any]:
    """Per-axis means of several :func:`shared.metrics.axis_metrics` results, and their overall means.

    Returns ``{"cc": {x, y, z}, "rmse_cm": {x, y, z}, "trials": n, "cc_mean": .., "rmse_cm_mean": ..}``
    (NaN CCs of a constant trajectory are left out of the means).
    """
    import numpy as np

    if not metrics:
        raise ValueError("mean_metrics needs at least one trial's metrics")
    out: dict[str, Any] = {"trials": len(metrics)}
    for key in ("cc", "rmse_cm"):
        per_axis = {}
        for ax in AXES:
            values = np.array([m[key][ax] for m in metrics], dtype=np.float64)
            values = values[np.isfinite(values)]
            per_axis[ax] = float(values.mean()) if values.size else float("nan")
        out[key] = per_axis
        finite = [v for v in per_axis.values() if np.isfinite(v)]
        out[f"{key}_mean"] = float(np.mean(finite)) if finite else float("nan")
    return out


def model_announcement(payload: bytes, *, subject: str = "", trained_on_session: str = "") -> Any:
    """A :class:`ModelAnnouncement` carrying a model file's exact bytes (its version is their hash).

    Unlike :func:`shared.live.models.announcement`, nothing is re-serialised, so the version on the bus
    is the registry's.
    """
    from shared import messages
    from shared.live.models import MEDIA_TYPE

    model = loads_model(payload)
    msg = messages.ModelAnnouncement(
        model_version=model_version(payload), sha256=hashlib.sha256(payload).hexdigest(), subject=subject,
        trained_on_session=trained_on_session, n_inputs=model.pca.n_components, n_outputs=3,
        order=model.system.order, model=payload, media_type=MEDIA_TYPE,
    )
    return msg


def _clean(value: Any) -> Any:
    """NaN and infinity as None, recursively (JSON and DuckDB both want that)."""
    if isinstance(value, float) and (value != value or value in (float("inf"), float("-inf"))):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


@dataclass
class ModelEntry:
    """One registered model (a row of ``registry_models``); times in ns since the epoch."""

    model_version: str
    subject: str
    inputs: str
    training_sessions: list[str]
    validation_sessions: list[str]
    hyperparameters: dict[str, Any]
    model_order: int | None
    n_inputs: int | None
    channels: list[str]
    validation_cc: float | None
    validation_rmse_m: float | None
    validation: dict[str, Any] | None
    file: str
    sha256: str
    bytes: int
    trained_ns: int | None
    registered_ns: int
    job_id: str | None
    source: str

    def to_dict(self) -> dict[str, Any]:
        return _clean(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelEntry:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class Promotion:
    """One promotion (a row of ``registry_promotions``)."""

    subject: str
    inputs: str
    seq: int
    model_version: str
    previous_version: str | None
    promoted_ns: int
    reason: str
    job_id: str | None
    changed: bool = True  # False when the model was already current (nothing was written)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Promotion:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class Job:
    """One retraining job (a row of ``training_jobs``); times in ns since the epoch."""

    job_id: str
    subject: str
    inputs: str
    trigger_kind: str
    reason: str
    dedupe_key: str | None
    state: str
    outcome: str | None
    requested_by: str
    trainer: str | None
    parameters: dict[str, Any]
    queued_ns: int
    started_ns: int | None
    finished_ns: int | None
    seconds: float | None
    current_version: str | None
    candidate_version: str | None
    current_cc: float | None
    candidate_cc: float | None
    training_sessions: list[str] = field(default_factory=list)
    holdout_sessions: list[str] = field(default_factory=list)
    error: str | None = None
    detail: dict[str, Any] = field(default_factory=dict)

    @property
    def finished(self) -> bool:
        return self.state in ("done", "failed")

    def to_dict(self) -> dict[str, Any]:
        return _clean(asdict(self))

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Job:
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


_MODEL_COLUMNS = (
    "model_version, subject, inputs, training_sessions, validation_sessions, hyperparameters, model_order, "
    "n_inputs, channels, validation_cc, validation_rmse_m, validation, file, sha256, bytes, "
    "epoch_ns(trained_at) AS trained_ns, epoch_ns(registered_at) AS registered_ns, job_id, source"
)
_JOB_COLUMNS = (
    "job_id, subject, inputs, trigger_kind, reason, dedupe_key, state, outcome, requested_by, trainer, parameters, "
    "epoch_ns(queued_at) AS queued_ns, epoch_ns(started_at) AS started_ns, epoch_ns(finished_at) AS finished_ns, "
    "seconds, current_version, candidate_version, current_cc, candidate_cc, training_sessions, holdout_sessions, "
    "error, detail"
)
_JSON_FIELDS = ("hyperparameters", "validation", "parameters", "detail")


def _us(ns: int | None) -> int | None:
    return None if ns is None else int(ns) // 1000


def _json(value: Any) -> str | None:
    return None if value is None else json.dumps(_clean(value), sort_keys=True)


class Registry:
    """The registry tables of a :class:`Catalog`, and the model files under the lake.

    Parameters
    ----------
    catalog
        The catalog; open for writing to register, promote and run jobs (only the catalog owner
        does), read-only for listing.
    lake
        The lake whose ``_models`` folder holds the model files.
    clock_ns
        Wall clock, ns since the epoch (injectable for tests).
    """

    def __init__(self, catalog: Catalog, lake: Lake, *, clock_ns: Any = time.time_ns) -> None:
        if catalog.schema_version < 3:
            raise RegistryError(f"the catalog {catalog.path} predates the model registry; open it for writing once to migrate")
        self.catalog = catalog
        self.lake = lake
        self.clock_ns = clock_ns
        self.read_only = catalog.read_only
        # One cursor of our own (a second connection to the same database), so that registry calls
        # never wait for the catalog's lock while it indexes a lake; writes are serialised here.
        with catalog._lock:
            self._cur = catalog._con.cursor()
        self._lock = threading.RLock()

    @property
    def models_root(self) -> Path:
        """``<lake>/_models``."""
        return self.lake.root / MODELS_DIR

    def close(self) -> None:
        with self._lock:
            self._cur.close()

    # --- plumbing -----------------------------------------------------------------------------------

    def _require_writable(self) -> None:
        if self.read_only:
            raise ReadOnlyError(f"the catalog {self.catalog.path} is open read-only; the registry writes through "
                                "the catalog owner (`neurogaze lake serve`)")

    def _rows(self, sql: str, params: Sequence[Any] | None = None) -> list[dict[str, Any]]:
        with self._lock:
            result = self._cur.execute(sql, params)
            names = [d[0] for d in result.description or []]
            rows = [dict(zip(names, row)) for row in result.fetchall()]
        for row in rows:
            for key in _JSON_FIELDS:
                if isinstance(row.get(key), str):
                    row[key] = json.loads(row[key])
        return rows

    def _execute(self, sql: str, params: Sequence[Any] | None = None) -> None:
        self._require_writable()
        with self._lock:
            self._cur.execute(sql, params)

    def sql(self, sql: str, params: Sequence[Any] | dict[str, Any] | None = None, *,
            max_rows: int | None = None) -> QueryResult:
        """A read-only query of the whole catalog (the same as :meth:`CatalogClient.sql`)."""
        return self.catalog.query(sql, params, max_rows=max_rows)

    # --- models -------------------------------------------------------------------------------------

    def register(
        self,
        model_json: bytes | str,
        *,
        subject: str,
        training_sessions: Iterable[str] = (),
        validation_sessions: Iterable[str] = (),
        validation: dict[str, Any] | None = None,
        hyperparameters: dict[str, Any] | None = None,
        job_id: str | None = None,
        source: str = "manual",
    ) -> ModelEntry:
        """Register a model file's exact bytes; returns its entry (the existing one if already registered).

        Raises
        ------
        RegistryError
            If the bytes are not a neurogaze model, the subject is not a valid name, or the version is
            already registered for another subject.
        """
        self._require_writable()
        payload = model_json.encode() if isinstance(model_json, str) else bytes(model_json)
        subject = _check_subject(subject)
        try:
            model = loads_model(payload)
            created = json.loads(payload).get("created", "")
        except ModelFileError as exc:
            raise RegistryError(f"cannot register: {exc}") from None
        version = model_version(payload)
        existing = self._model_row(version)
        if existing is not None:
            if existing.subject != subject:
                raise RegistryError(f"model {version} is already registered for subject {existing.subject!r}, not {subject!r}")
            return existing
        if hyperparameters is None:
            hyperparameters = asdict(model.config)
        # The fit's cross-validation (issue 15: each calibration recording decoded by a model fitted on
        # the other) goes with every model; it is the validation score when no held-out session is given.
        cv = model.provenance.get("cross_validation") if isinstance(model.provenance, dict) else None
        if isinstance(cv, dict) and "cc" in cv and "rmse_m" in cv:
            validation = dict(validation or {})
            validation["cross_validation"] = {"order": cv.get("order"), "cc": dict(zip(AXES, cv["cc"])),
                                              "rmse_cm": {a: float(v) * 100.0 for a, v in zip(AXES, cv["rmse_m"])}}
            if validation.get("cc_mean") is None:
                validation["cc_mean"] = float(sum(cv["cc"]) / len(cv["cc"]))
                validation["rmse_cm_mean"] = float(sum(cv["rmse_m"]) / len(cv["rmse_m"])) * 100.0
                validation["source"] = "cross-validation"
        digest = hashlib.sha256(payload).hexdigest()
        folder = self.models_root / subject
        path = folder / f"{version}.json"
        entry = ModelEntry(
            model_version=version, subject=subject, inputs=model.config.inputs,
            training_sessions=[str(s) for s in training_sessions], validation_sessions=[str(s) for s in validation_sessions],
            hyperparameters=hyperparameters, model_order=int(model.system.order), n_inputs=int(model.pca.n_components),
            channels=list(model.selected_channels),
            validation_cc=None if validation is None else validation.get("cc_mean"),
            validation_rmse_m=None if validation is None or validation.get("rmse_cm_mean") is None
            else float(validation["rmse_cm_mean"]) / 100.0,
            validation=validation, file=self.lake.relative(path), sha256=digest, bytes=len(payload),
            trained_ns=parse_created_ns(created if isinstance(created, str) else ""),
            registered_ns=int(self.clock_ns()), job_id=job_id, source=source,
        )
        entry = ModelEntry.from_dict(entry.to_dict())  # NaN -> None, as stored
        _write_atomic(path, payload)
        _write_atomic(folder / f"{version}.entry.json", json.dumps(entry.to_dict(), indent=1).encode())
        self._insert_model(entry)
        return entry

    def _insert_model(self, e: ModelEntry) -> None:
        self._execute(
            "INSERT INTO registry_models VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, make_timestamptz(?), "
            "make_timestamptz(?), ?, ?)",
            [e.model_version, e.subject, e.inputs, e.training_sessions, e.validation_sessions, _json(e.hyperparameters),
             e.model_order, e.n_inputs, e.channels, e.validation_cc, e.validation_rmse_m, _json(e.validation), e.file,
             e.sha256, e.bytes, _us(e.trained_ns), _us(e.registered_ns), e.job_id, e.source],
        )

    def _model_row(self, version: str) -> ModelEntry | None:
        rows = self._rows(f"SELECT {_MODEL_COLUMNS} FROM registry_models WHERE model_version = ?", [version])
        return ModelEntry.from_dict(rows[0]) if rows else None

    def model(self, version: str) -> ModelEntry:
        """The entry of ``version`` (or of the one version starting with it, at least 6 characters).

        Raises
        ------
        RegistryError
            If no model, or several, match.
        """
        entry = self._model_row(version)
        if entry is not None:
            return entry
        if len(version) >= 6:
            rows = self._rows(f"SELECT {_MODEL_COLUMNS} FROM registry_models WHERE starts_with(model_version, ?)", [version])
            if len(rows) == 1:
                return ModelEntry.from_dict(rows[0])
            if len(rows) > 1:
                raise RegistryError(f"{len(rows)} models start with {version!r}; give more of the version")
        raise RegistryError(f"no model {version!r} in the registry (see `neurogaze models ls`)")

    def model_bytes(self, version: str) -> bytes:
        """The model file of ``version``, checked against its registered SHA-256."""
        entry = self.model(version)
        path = self.lake.absolute(entry.file)
        try:
            payload = path.read_bytes()
        except OSError as exc:
            raise RegistryError(f"the file of model {entry.model_version} ({path}) cannot be read: {exc.strerror or exc}") from None
        if hashlib.sha256(payload).hexdigest() != entry.sha256:
            raise RegistryError(f"the file of model {entry.model_version} ({path}) does not match its registered SHA-256")
        return payload

    def models(self, subject: str | None = None, inputs: str | None = None) -> list[ModelEntry]:
        """Registered models, newest first (optionally of one subject and inputs)."""
        rows = self._rows(
            f"SELECT {_MODEL_COLUMNS} FROM registry_models WHERE (? IS NULL OR subject = ?) AND (? IS NULL OR inputs = ?) "
            "ORDER BY registered_at DESC, model_version", [subject, subject, inputs, inputs])
        return [ModelEntry.from_dict(r) for r in rows]

    def current(self, subject: str, inputs: str = "eeg") -> ModelEntry | None:
        """The current model of ``subject`` for ``inputs`` (its latest promotion), or None."""
        rows = self._rows("SELECT model_version FROM registry_current WHERE subject = ? AND inputs = ?",
                          [subject, _check_inputs(inputs)])
        return self.model(rows[0]["model_version"]) if rows else None

    def currents(self) -> list[tuple[str, str, str]]:
        """(subject, inputs, version) of every current model."""
        return [(r["subject"], r["inputs"], r["model_version"]) for r in
                self._rows("SELECT subject, inputs, model_version FROM registry_current ORDER BY subject, inputs")]

    def latest_promotion(self) -> Promotion | None:
        """The most recent promotion of any subject."""
        rows = self._rows("SELECT subject, inputs, seq, model_version, previous_version, epoch_ns(promoted_at) AS promoted_ns, "
                          "reason, job_id FROM registry_promotions ORDER BY promoted_at DESC, seq DESC LIMIT 1")
        return Promotion.from_dict(rows[0]) if rows else None

    def promotions(self, subject: str | None = None) -> list[Promotion]:
        """Every promotion, oldest first."""
        rows = self._rows("SELECT subject, inputs, seq, model_version, previous_version, epoch_ns(promoted_at) AS promoted_ns, "
                          "reason, job_id FROM registry_promotions WHERE (? IS NULL OR subject = ?) ORDER BY subject, inputs, seq",
                          [subject, subject])
        return [Promotion.from_dict(r) for r in rows]

    def promote(self, version: str, *, reason: str, job_id: str | None = None,
                expected_current: str | None | object = ..., ) -> Promotion:
        """Make ``version`` the current model of its subject and inputs.

        Parameters
        ----------
        expected_current
            If given (a version, or None for "no current model"), promote only if that is still the
            current model: a job compared its candidate with it, and the comparison is void otherwise.

        Raises
        ------
        PromotionConflict
            If ``expected_current`` no longer holds.
        RegistryError
            If the model is unknown.
        """
        self._require_writable()
        with self._lock:
            entry = self.model(version)
            current = self.current(entry.subject, entry.inputs)
            now_version = current.model_version if current is not None else None
            if expected_current is not ... and expected_current != now_version:
                raise PromotionConflict(
                    f"the current {entry.inputs.upper()} model of subject {entry.subject} is now {now_version or 'none'}, "
                    f"not {expected_current or 'none'} as when the job compared against it; not promoting {entry.model_version}"
                )
            last = self._rows("SELECT max(seq) AS seq FROM registry_promotions WHERE subject = ? AND inputs = ?",
                              [entry.subject, entry.inputs])[0]["seq"] or 0
            if now_version == entry.model_version:
                previous = self._rows("SELECT previous_version, epoch_ns(promoted_at) AS ns, reason, job_id FROM registry_promotions "
                                      "WHERE subject = ? AND inputs = ? AND seq = ?", [entry.subject, entry.inputs, last])[0]
                return Promotion(entry.subject, entry.inputs, int(last), entry.model_version, previous["previous_version"],
                                 int(previous["ns"]), previous["reason"], previous["job_id"], changed=False)
            promotion = Promotion(entry.subject, entry.inputs, int(last) + 1, entry.model_version, now_version,
                                  int(self.clock_ns()), str(reason), job_id)
            self._insert_promotion(promotion)
            _append_line(self.models_root / PROMOTIONS_FILE, json.dumps(promotion.to_dict(), sort_keys=True))
            return promotion

    def _insert_promotion(self, p: Promotion) -> None:
        self._execute("INSERT INTO registry_promotions VALUES (?, ?, ?, ?, ?, make_timestamptz(?), ?, ?)",
                      [p.subject, p.inputs, p.seq, p.model_version, p.previous_version, _us(p.promoted_ns), p.reason, p.job_id])

    def sync_from_files(self) -> dict[str, int]:
        """Bring back models and promotions the files have and the catalog lacks (a rebuilt catalog).

        Returns the counts ``{"models": n, "promotions": n}`` added.
        """
        self._require_writable()
        added = {"models": 0, "promotions": 0}
        root = self.models_root
        if not root.is_dir():
            return added
        with self._lock:
            known = {r["model_version"] for r in self._rows("SELECT model_version FROM registry_models")}
            for entry_file in sorted(root.glob("*/*.entry.json")):
                try:
                    entry = ModelEntry.from_dict(json.loads(entry_file.read_text(encoding="utf-8")))
                except (OSError, ValueError, TypeError):
                    continue  # a torn or foreign file: its model can be registered again by hand
                if entry.model_version not in known and self.lake.absolute(entry.file).is_file():
                    self._insert_model(entry)
                    known.add(entry.model_version)
                    added["models"] += 1
            lines = root / PROMOTIONS_FILE
            if lines.is_file():
                have = {(r["subject"], r["inputs"], r["seq"]) for r in
                        self._rows("SELECT subject, inputs, seq FROM registry_promotions")}
                for line in lines.read_text(encoding="utf-8").splitlines():
                    try:
                        p = Promotion.from_dict(json.loads(line))
                    except (ValueError, TypeError):
                        continue
                    if (p.subject, p.inputs, p.seq) not in have and p.model_version in known:
                        self._insert_promotion(p)
                        have.add((p.subject, p.inputs, p.seq))
                        added["promotions"] += 1
        return added

    # --- jobs ---------------------------------------------------------------------------------------

    def submit(self, subject: str, inputs: str, trigger: str, reason: str, *, requested_by: str,
               dedupe_key: str | None = None, parameters: dict[str, Any] | None = None) -> tuple[Job, bool]:
        """Queue a retraining job; returns (job, created).

        Not created (the existing job is returned) when ``dedupe_key`` names a job already submitted
        (one job per schedule slot or drift observation, however many trainers noticed it), or when
        a job of the same subject and inputs is still queued or running.
        """
        self._require_writable()
        subject = _check_subject(subject)
        _check_inputs(inputs)
        if trigger not in TRIGGERS:
            raise RegistryError(f"a job's trigger must be one of {', '.join(TRIGGERS)}, got {trigger!r}")
        with self._lock:
            if dedupe_key:
                rows = self._rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE dedupe_key = ?", [dedupe_key])
                if rows:
                    return Job.from_dict(rows[0]), False
            rows = self._rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE subject = ? AND inputs = ? AND state IN "
                              "('queued', 'running') ORDER BY queued_at LIMIT 1", [subject, inputs])
            if rows:
                return Job.from_dict(rows[0]), False
            job_id = uuid.uuid4().hex[:12]
            now = int(self.clock_ns())
            current = self.current(subject, inputs)
            self._execute(
                "INSERT INTO training_jobs (job_id, subject, inputs, trigger_kind, reason, dedupe_key, state, requested_by, "
                "parameters, queued_at, current_version) VALUES (?, ?, ?, ?, ?, ?, 'queued', ?, ?, make_timestamptz(?), ?)",
                [job_id, subject, inputs, trigger, str(reason), dedupe_key, str(requested_by), _json(parameters or {}),
                 _us(now), current.model_version if current else None],
            )
            self.log(job_id, f"queued ({trigger}): {reason}; requested by {requested_by}")
            return self.job(job_id), True

    def job(self, job_id: str) -> Job:
        rows = self._rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE job_id = ?", [job_id])
        if not rows:
            raise RegistryError(f"no training job {job_id!r} (see `neurogaze models jobs`)")
        return Job.from_dict(rows[0])

    def jobs(self, subject: str | None = None, state: str | None = None, limit: int = 50) -> list[Job]:
        """Jobs, newest first."""
        if state is not None and state not in JOB_STATES:
            raise RegistryError(f"a job state is one of {', '.join(JOB_STATES)}, got {state!r}")
        rows = self._rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE (? IS NULL OR subject = ?) AND (? IS NULL OR state = ?) "
                          "ORDER BY queued_at DESC, job_id LIMIT ?", [subject, subject, state, state, int(limit)])
        return [Job.from_dict(r) for r in rows]

    def queued_jobs(self) -> list[Job]:
        """Jobs waiting for a trainer, oldest first."""
        rows = self._rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE state = 'queued' ORDER BY queued_at, job_id")
        return [Job.from_dict(r) for r in rows]

    def claim(self, job_id: str, trainer: str) -> Job | None:
        """Move a queued job to ``running`` for ``trainer``; None if it is not queued any more.

        The compare-and-set that makes a job run once, however many trainers are offered it.
        """
        self._require_writable()
        with self._lock:
            job = self.job(job_id)
            if job.state != "queued":
                return None
            self._execute("UPDATE training_jobs SET state = 'running', trainer = ?, started_at = make_timestamptz(?) "
                          "WHERE job_id = ? AND state = 'queued'", [trainer, _us(int(self.clock_ns())), job_id])
            self.log(job_id, f"running on {trainer}")
            return self.job(job_id)

    def log(self, job_id: str, message: str, level: str = "info") -> None:
        """Append one line to a job's log."""
        self._require_writable()
        if level not in ("debug", "info", "warning", "error"):
            raise RegistryError(f"a log level is debug, info, warning or error, got {level!r}")
        with self._lock:
            seq = self._rows("SELECT coalesce(max(seq), 0) + 1 AS seq FROM training_job_log WHERE job_id = ?", [job_id])[0]["seq"]
            self._execute("INSERT INTO training_job_log VALUES (?, ?, make_timestamptz(?), ?, ?)",
                          [job_id, int(seq), _us(int(self.clock_ns())), level, str(message)])

    def job_log(self, job_id: str) -> list[dict[str, Any]]:
        """A job's log lines ``{"seq", "logged_ns", "level", "message"}``, in order."""
        return self._rows("SELECT seq, epoch_ns(logged_at) AS logged_ns, level, message FROM training_job_log "
                          "WHERE job_id = ? ORDER BY seq", [job_id])

    def finish(self, job_id: str, state: str, *, trainer: str | None = None, outcome: str | None = None,
               error: str | None = None, candidate_version: str | None = None, current_version: str | None | object = ...,
               current_cc: float | None = None, candidate_cc: float | None = None,
               training_sessions: Sequence[str] = (), holdout_sessions: Sequence[str] = (),
               detail: dict[str, Any] | None = None) -> Job:
        """End a job as ``done`` (with an ``outcome``) or ``failed`` (with an ``error``).

        A running job is ended by the trainer that runs it; a queued one can only fail (cancelled).

        Raises
        ------
        RegistryError
            For an unknown job, a job already finished, another trainer's job, or a bad state/outcome.
        """
        self._require_writable()
        if state not in ("done", "failed"):
            raise RegistryError(f"a job ends as done or failed, got {state!r}")
        if state == "done" and outcome not in OUTCOMES:
            raise RegistryError(f"a done job's outcome is one of {', '.join(OUTCOMES)}, got {outcome!r}")
        with self._lock:
            job = self.job(job_id)
            if job.finished:
                raise RegistryError(f"job {job_id} already ended ({job.state})")
            if job.state == "running" and trainer is not None and job.trainer != trainer:
                raise RegistryError(f"job {job_id} runs on {job.trainer}, not {trainer}")
            if job.state == "queued" and state == "done":
                raise RegistryError(f"job {job_id} never ran; it can only be failed (cancelled)")
            now = int(self.clock_ns())
            seconds = None if job.started_ns is None else (now - job.started_ns) / 1e9
            cur = job.current_version if current_version is ... else current_version
            self._execute(
                "UPDATE training_jobs SET state = ?, outcome = ?, error = ?, finished_at = make_timestamptz(?), seconds = ?, "
                "candidate_version = ?, current_version = ?, current_cc = ?, candidate_cc = ?, training_sessions = ?, "
                "holdout_sessions = ?, detail = ? WHERE job_id = ?",
                [state, outcome if state == "done" else None, error, _us(now), seconds, candidate_version, cur,
                 _clean(current_cc), _clean(candidate_cc), list(training_sessions), list(holdout_sessions),
                 _json(detail or {}), job_id],
            )
            self.log(job_id, f"{state}: {outcome}" if state == "done" else f"failed: {error}",
                     "info" if state == "done" else "error")
            return self.job(job_id)

    def fail_running(self, trainer: str, reason: str) -> list[str]:
        """Fail every job running on ``trainer`` (it went away); returns their ids."""
        self._require_writable()
        with self._lock:
            ids = [r["job_id"] for r in self._rows("SELECT job_id FROM training_jobs WHERE state = 'running' AND trainer = ?",
                                                   [trainer])]
            for job_id in ids:
                self.finish(job_id, "failed", error=reason)
            return ids

    # --- scores -------------------------------------------------------------------------------------

    def record_scores(self, rows: Sequence[dict[str, Any]], *, role: str, job_id: str | None = None) -> int:
        """Store scores ``{"model_version", "session_id", "phase", "trial", "axis", "cc", "rmse_m"}`` (replacing
        earlier ones of the same model, session, trial, axis and role); returns how many."""
        self._require_writable()
        if role not in SCORE_ROLES:
            raise RegistryError(f"a score's role is one of {', '.join(SCORE_ROLES)}, got {role!r}")
        now = _us(int(self.clock_ns()))
        with self._lock:
            for r in rows:
                if r.get("axis") not in AXES:
                    raise RegistryError(f"a score's axis is x, y or z, got {r.get('axis')!r}")
                self._execute(
                    "INSERT OR REPLACE INTO model_scores (model_version, session_id, phase, trial, axis, cc, rmse_m, role, "
                    "job_id, scored_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, make_timestamptz(?))",
                    [str(r["model_version"]), str(r["session_id"]), str(r.get("phase", "test")), int(r.get("trial", 0)),
                     r["axis"], _clean(r.get("cc")), _clean(r.get("rmse_m")), role, job_id, now],
                )
        return len(rows)


def _write_atomic(path: Path, payload: bytes) -> None:
    """Write ``payload`` to ``path`` through a temporary file and a rename (never half a file)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.is_file() and path.read_bytes() == payload:
            return
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_bytes(payload)
        os.replace(tmp, path)
    except OSError as exc:
        raise RegistryError(f"cannot write {path}: {exc.strerror or exc}") from None


def _append_line(path: Path, line: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
    except OSError as exc:
        raise RegistryError(f"cannot append to {path}: {exc.strerror or exc}") from None
