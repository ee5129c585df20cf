"""The models of the registry: every fitted model, and which one is current per subject and inputs.

``registry_models`` holds each model with its version (the first 16 hex digits of its file's
SHA-256, as on the bus), subject, inputs (EEG or EMG), training sessions, hyper-parameters,
validation metrics (CC of eq. 27 and RMSE of eq. 26 on held-out sessions) and file;
``registry_promotions`` the promotions in order; a subject's current model (per inputs) is its
latest one (view ``registry_current``).  Each model's bytes and entry, and each promotion, are also
written to the lake's ``_models`` folder (:class:`~storage.registry.model_files.ModelFiles`), from
which :meth:`ModelRegistry.sync_from_files` restores a rebuilt catalog.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import asdict
from typing import Any

from shared.live.models import model_version
from shared.metrics import AXES
from shared.model_file import ModelFileError, loads_model
from storage.facts import parse_created_ns
from storage.registry.model_files import ModelFiles
from storage.registry.records import (
    ModelEntry,
    Promotion,
    PromotionConflict,
    RegistryError,
    check_inputs,
    check_subject,
    to_json,
    us,
)
from storage.registry.tables import RegistryTables

__all__ = ["ModelRegistry"]

_MODEL_COLUMNS = (
    "model_version, subject, inputs, training_sessions, validation_sessions, hyperparameters, model_order, "
    "n_inputs, channels, validation_cc, validation_rmse_m, validation, file, sha256, bytes, "
    "epoch_ns(trained_at) AS trained_ns, epoch_ns(registered_at) AS registered_ns, job_id, source"
)


class ModelRegistry:
    """Register, look up and promote models.

    Parameters
    ----------
    tables
        The registry's tables (writable to register and promote).
    files
        The lake's ``_models`` folder.
    """

    def __init__(self, tables: RegistryTables, files: ModelFiles) -> None:
        self.tables = tables
        self.files = files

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
        self.tables.require_writable()
        payload = model_json.encode() if isinstance(model_json, str) else bytes(model_json)
        subject = check_subject(subject)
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
        path = self.files.model_path(subject, version)
        entry = ModelEntry(
            model_version=version, subject=subject, inputs=model.config.inputs,
            training_sessions=[str(s) for s in training_sessions], validation_sessions=[str(s) for s in validation_sessions],
            hyperparameters=hyperparameters, model_order=int(model.system.order), n_inputs=int(model.pca.n_components),
            channels=list(model.selected_channels),
            validation_cc=None if validation is None else validation.get("cc_mean"),
            validation_rmse_m=None if validation is None or validation.get("rmse_cm_mean") is None
            else float(validation["rmse_cm_mean"]) / 100.0,
            validation=validation, file=self.files.lake.relative(path), sha256=digest, bytes=len(payload),
            trained_ns=parse_created_ns(created if isinstance(created, str) else ""),
            registered_ns=self.tables.now_ns(), job_id=job_id, source=source,
        )
        entry = ModelEntry.from_dict(entry.to_dict())  # NaN -> None, as stored
        self.files.write_model(entry, payload)
        self._insert_model(entry)
        return entry

    def _insert_model(self, e: ModelEntry) -> None:
        self.tables.execute(
            "INSERT INTO registry_models VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, make_timestamptz(?), "
            "make_timestamptz(?), ?, ?)",
            [e.model_version, e.subject, e.inputs, e.training_sessions, e.validation_sessions, to_json(e.hyperparameters),
             e.model_order, e.n_inputs, e.channels, e.validation_cc, e.validation_rmse_m, to_json(e.validation), e.file,
             e.sha256, e.bytes, us(e.trained_ns), us(e.registered_ns), e.job_id, e.source],
        )

    def _model_row(self, version: str) -> ModelEntry | None:
        rows = self.tables.rows(f"SELECT {_MODEL_COLUMNS} FROM registry_models WHERE model_version = ?", [version])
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
            rows = self.tables.rows(f"SELECT {_MODEL_COLUMNS} FROM registry_models WHERE starts_with(model_version, ?)", [version])
            if len(rows) == 1:
                return ModelEntry.from_dict(rows[0])
            if len(rows) > 1:
                raise RegistryError(f"{len(rows)} models start with {version!r}; give more of the version")
        raise RegistryError(f"no model {version!r} in the registry (see `neurogaze models ls`)")

    def model_bytes(self, version: str) -> bytes:
        """The model file of ``version``, checked against its registered SHA-256."""
        return self.files.read_model(self.model(version))

    def models(self, subject: str | None = None, inputs: str | None = None) -> list[ModelEntry]:
        """Registered models, newest first (optionally of one subject and inputs)."""
        rows = self.tables.rows(
            f"SELECT {_MODEL_COLUMNS} FROM registry_models WHERE (? IS NULL OR subject = ?) AND (? IS NULL OR inputs = ?) "
            "ORDER BY registered_at DESC, model_version", [subject, subject, inputs, inputs])
        return [ModelEntry.from_dict(r) for r in rows]

    def current(self, subject: str, inputs: str = "eeg") -> ModelEntry | None:
        """The current model of ``subject`` for ``inputs`` (its latest promotion), or None."""
        rows = self.tables.rows("SELECT model_version FROM registry_current WHERE subject = ? AND inputs = ?",
                          [subject, check_inputs(inputs)])
        return self.model(rows[0]["model_version"]) if rows else None

    def currents(self) -> list[tuple[str, str, str]]:
        """(subject, inputs, version) of every current model."""
        return [(r["subject"], r["inputs"], r["model_version"]) for r in
                self.tables.rows("SELECT subject, inputs, model_version FROM registry_current ORDER BY subject, inputs")]

    def latest_promotion(self) -> Promotion | None:
        """The most recent promotion of any subject."""
        rows = self.tables.rows("SELECT subject, inputs, seq, model_version, previous_version, epoch_ns(promoted_at) AS promoted_ns, "
                          "reason, job_id FROM registry_promotions ORDER BY promoted_at DESC, seq DESC LIMIT 1")
        return Promotion.from_dict(rows[0]) if rows else None

    def promotions(self, subject: str | None = None) -> list[Promotion]:
        """Every promotion, oldest first."""
        rows = self.tables.rows("SELECT subject, inputs, seq, model_version, previous_version, epoch_ns(promoted_at) AS promoted_ns, "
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
        self.tables.require_writable()
        with self.tables.lock:
            entry = self.model(version)
            current = self.current(entry.subject, entry.inputs)
            now_version = current.model_version if current is not None else None
            if expected_current is not ... and expected_current != now_version:
                raise PromotionConflict(
                    f"the current {entry.inputs.upper()} model of subject {entry.subject} is now {now_version or 'none'}, "
                    f"not {expected_current or 'none'} as when the job compared against it; not promoting {entry.model_version}"
                )
            last = self.tables.rows("SELECT max(seq) AS seq FROM registry_promotions WHERE subject = ? AND inputs = ?",
                              [entry.subject, entry.inputs])[0]["seq"] or 0
            if now_version == entry.model_version:
                previous = self.tables.rows("SELECT previous_version, epoch_ns(promoted_at) AS ns, reason, job_id FROM registry_promotions "
                                      "WHERE subject = ? AND inputs = ? AND seq = ?", [entry.subject, entry.inputs, last])[0]
                return Promotion(entry.subject, entry.inputs, int(last), entry.model_version, previous["previous_version"],
                                 int(previous["ns"]), previous["reason"], previous["job_id"], changed=False)
            promotion = Promotion(entry.subject, entry.inputs, int(last) + 1, entry.model_version, now_version,
                                  self.tables.now_ns(), str(reason), job_id)
            self._insert_promotion(promotion)
            self.files.append_promotion(promotion)
            return promotion

    def _insert_promotion(self, p: Promotion) -> None:
        self.tables.execute("INSERT INTO registry_promotions VALUES (?, ?, ?, ?, ?, make_timestamptz(?), ?, ?)",
                      [p.subject, p.inputs, p.seq, p.model_version, p.previous_version, us(p.promoted_ns), p.reason, p.job_id])

    def sync_from_files(self) -> dict[str, int]:
        """Bring back models and promotions the files have and the catalog lacks (a rebuilt catalog).

        Returns the counts ``{"models": n, "promotions": n}`` added.
        """
        self.tables.require_writable()
        added = {"models": 0, "promotions": 0}
        if not self.files.root.is_dir():
            return added
        with self.tables.lock:
            known = {r["model_version"] for r in self.tables.rows("SELECT model_version FROM registry_models")}
            for entry in self.files.entries():
                if entry.model_version not in known and self.files.has_model_file(entry):
                    self._insert_model(entry)
                    known.add(entry.model_version)
                    added["models"] += 1
            have = {(r["subject"], r["inputs"], r["seq"]) for r in
                    self.tables.rows("SELECT subject, inputs, seq FROM registry_promotions")}
            for p in self.files.promotions():
                if (p.subject, p.inputs, p.seq) not in have and p.model_version in known:
                    self._insert_promotion(p)
                    have.add((p.subject, p.inputs, p.seq))
                    added["promotions"] += 1
        return added
