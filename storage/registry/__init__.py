"""The model registry: every fitted model, which one is current per subject, the retraining jobs, scores.

Its tables live in the catalog (``storage/migrations/0003_registry.sql``), written only by the
process that holds it (the catalog owner, ``services.catalog``); everyone else goes through
:class:`storage.registry.client.RegistryClient`, which has the same methods as :class:`Registry`.
One module per concern:

:mod:`~storage.registry.records`
    the rows as records (:class:`ModelEntry`, :class:`Promotion`, :class:`Job`), the errors and
    vocabularies, :func:`mean_metrics`, :func:`model_announcement`;
:mod:`~storage.registry.tables`
    the registry's cursor and lock into the catalog;
:mod:`~storage.registry.models`
    ``registry_models`` and ``registry_promotions``: register, look up, promote;
:mod:`~storage.registry.model_files`
    the model files beside the session files (``<lake>/_models``), from which a catalog rebuilt
    from nothing gets its models and promotions back (:meth:`Registry.sync_from_files`, run by the
    owner at start);
:mod:`~storage.registry.jobs`
    ``training_jobs`` and ``training_job_log``: the job queue, exactly-once hand-out by a
    compare-and-set (:meth:`Registry.claim`);
:mod:`~storage.registry.scores`
    ``model_scores``.

:class:`Registry` puts them together over one catalog and lake, with every method of the parts.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from storage.catalog import Catalog, QueryResult
from storage.lake import Lake
from storage.registry.jobs import JobQueue
from storage.registry.model_files import ModelFiles
from storage.registry.models import ModelRegistry
from storage.registry.records import (
    INPUTS,
    JOB_STATES,
    MODELS_DIR,
    OUTCOMES,
    SCORE_ROLES,
    TRIGGERS,
    Job,
    ModelEntry,
    Promotion,
    PromotionConflict,
    RegistryError,
    mean_metrics,
    model_announcement,
)
from storage.registry.scores import ScoreTable
from storage.registry.tables import RegistryTables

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

    Attributes
    ----------
    model_registry : ModelRegistry
        Models and promotions.
    job_queue : JobQueue
        Retraining jobs.
    score_table : ScoreTable
        Scores of models on sessions.
    files : ModelFiles
        The ``_models`` folder.
    """

    def __init__(self, catalog: Catalog, lake: Lake, *, clock_ns: Any = time.time_ns) -> None:
        self.tables = RegistryTables(catalog, clock_ns=clock_ns)
        self.catalog = catalog
        self.lake = lake
        self.clock_ns = clock_ns
        self.read_only = catalog.read_only
        self.files = ModelFiles(lake)
        self.model_registry = ModelRegistry(self.tables, self.files)
        self.job_queue = JobQueue(self.tables, self.model_registry)
        self.score_table = ScoreTable(self.tables)

    @property
    def models_root(self) -> Path:
        """``<lake>/_models``."""
        return self.files.root

    def close(self) -> None:
        self.tables.close()

    def sql(self, sql: str, params: Sequence[Any] | dict[str, Any] | None = None, *,
            max_rows: int | None = None) -> QueryResult:
        """A read-only query of the whole catalog (the same as :meth:`CatalogClient.sql`)."""
        return self.catalog.query(sql, params, max_rows=max_rows)

    # --- models and promotions (ModelRegistry) -------------------------------------------------------

    def register(self, model_json: bytes | str, *, subject: str, training_sessions: Iterable[str] = (),
                 validation_sessions: Iterable[str] = (), validation: dict[str, Any] | None = None,
                 hyperparameters: dict[str, Any] | None = None, job_id: str | None = None,
                 source: str = "manual") -> ModelEntry:
        """:meth:`ModelRegistry.register`."""
        return self.model_registry.register(model_json, subject=subject, training_sessions=training_sessions,
                                            validation_sessions=validation_sessions, validation=validation,
                                            hyperparameters=hyperparameters, job_id=job_id, source=source)

    def model(self, version: str) -> ModelEntry:
        """:meth:`ModelRegistry.model`."""
        return self.model_registry.model(version)

    def model_bytes(self, version: str) -> bytes:
        """:meth:`ModelRegistry.model_bytes`."""
        return self.model_registry.model_bytes(version)

    def models(self, subject: str | None = None, inputs: str | None = None) -> list[ModelEntry]:
        """:meth:`ModelRegistry.models`."""
        return self.model_registry.models(subject, inputs)

    def current(self, subject: str, inputs: str = "eeg") -> ModelEntry | None:
        """:meth:`ModelRegistry.current`."""
        return self.model_registry.current(subject, inputs)

    def currents(self) -> list[tuple[str, str, str]]:
        """:meth:`ModelRegistry.currents`."""
        return self.model_registry.currents()

    def latest_promotion(self) -> Promotion | None:
        """:meth:`ModelRegistry.latest_promotion`."""
        return self.model_registry.latest_promotion()

    def promotions(self, subject: str | None = None) -> list[Promotion]:
        """:meth:`ModelRegistry.promotions`."""
        return self.model_registry.promotions(subject)

    def promote(self, version: str, *, reason: str, job_id: str | None = None,
                expected_current: str | None | object = ...) -> Promotion:
        """:meth:`ModelRegistry.promote`."""
        return self.model_registry.promote(version, reason=reason, job_id=job_id, expected_current=expected_current)

    def sync_from_files(self) -> dict[str, int]:
        """:meth:`ModelRegistry.sync_from_files`."""
        return self.model_registry.sync_from_files()

    # --- jobs (JobQueue) -------------------------------------------------------------------------------

    def submit(self, subject: str, inputs: str, trigger: str, reason: str, *, requested_by: str,
               dedupe_key: str | None = None, parameters: dict[str, Any] | None = None) -> tuple[Job, bool]:
        """:meth:`JobQueue.submit`."""
        return self.job_queue.submit(subject, inputs, trigger, reason, requested_by=requested_by,
                                     dedupe_key=dedupe_key, parameters=parameters)

    def job(self, job_id: str) -> Job:
        """:meth:`JobQueue.job`."""
        return self.job_queue.job(job_id)

    def jobs(self, subject: str | None = None, state: str | None = None, limit: int = 50) -> list[Job]:
        """:meth:`JobQueue.jobs`."""
        return self.job_queue.jobs(subject, state, limit)

    def queued_jobs(self) -> list[Job]:
        """:meth:`JobQueue.queued_jobs`."""
        return self.job_queue.queued_jobs()

    def claim(self, job_id: str, trainer: str) -> Job | None:
        """:meth:`JobQueue.claim`."""
        return self.job_queue.claim(job_id, trainer)

    def log(self, job_id: str, message: str, level: str = "info") -> None:
        """:meth:`JobQueue.log`."""
        self.job_queue.log(job_id, message, level)

    def job_log(self, job_id: str) -> list[dict[str, Any]]:
        """:meth:`JobQueue.job_log`."""
        return self.job_queue.job_log(job_id)

    def finish(self, job_id: str, state: str, **fields: Any) -> Job:
        """:meth:`JobQueue.finish`."""
        return self.job_queue.finish(job_id, state, **fields)

    def fail_running(self, trainer: str, reason: str) -> list[str]:
        """:meth:`JobQueue.fail_running`."""
        return self.job_queue.fail_running(trainer, reason)

    # --- scores (ScoreTable) ---------------------------------------------------------------------------

    def record_scores(self, rows: Sequence[dict[str, Any]], *, role: str, job_id: str | None = None) -> int:
        """:meth:`ScoreTable.record_scores`."""
        return self.score_table.record_scores(rows, role=role, job_id=job_id)
