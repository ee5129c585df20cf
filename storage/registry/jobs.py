"""The registry's job queue: retraining jobs (queued -> running -> done | failed) and their logs.

``training_jobs`` holds who asked, why, which trainer ran a job, when, and the outcome;
``training_job_log`` a job's log lines.  Jobs are history: they are kept in the catalog only (a
rebuilt catalog starts with none).

Job hand-out is exactly-once by construction: a job leaves ``queued`` only through
:meth:`JobQueue.claim`, a compare-and-set under the registry's lock in the single writer process,
so two trainers offered the same job cannot both run it.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from typing import Any

from storage.registry.models import ModelRegistry
from storage.registry.records import (
    JOB_STATES,
    OUTCOMES,
    TRIGGERS,
    Job,
    RegistryError,
    check_inputs,
    check_subject,
    clean,
    to_json,
    us,
)
from storage.registry.tables import RegistryTables

__all__ = ["JobQueue"]

_JOB_COLUMNS = (
    "job_id, subject, inputs, trigger_kind, reason, dedupe_key, state, outcome, requested_by, trainer, parameters, "
    "epoch_ns(queued_at) AS queued_ns, epoch_ns(started_at) AS started_ns, epoch_ns(finished_at) AS finished_ns, "
    "seconds, current_version, candidate_version, current_cc, candidate_cc, training_sessions, holdout_sessions, "
    "error, detail"
)


class JobQueue:
    """Submit, claim, log and end retraining jobs.

    Parameters
    ----------
    tables
        The registry's tables (writable to change a job).
    models
        The models (a job records the current model when it is queued).
    """

    def __init__(self, tables: RegistryTables, models: ModelRegistry) -> None:
        self.tables = tables
        self.models = models

    def submit(self, subject: str, inputs: str, trigger: str, reason: str, *, requested_by: str,
               dedupe_key: str | None = None, parameters: dict[str, Any] | None = None) -> tuple[Job, bool]:
        """Queue a retraining job; returns (job, created).

        Not created (the existing job is returned) when ``dedupe_key`` names a job already submitted
        (one job per schedule slot or drift observation, however many trainers noticed it), or when
        a job of the same subject and inputs is still queued or running.
        """
        self.tables.require_writable()
        subject = check_subject(subject)
        check_inputs(inputs)
        if trigger not in TRIGGERS:
            raise RegistryError(f"a job's trigger must be one of {', '.join(TRIGGERS)}, got {trigger!r}")
        with self.tables.lock:
            if dedupe_key:
                rows = self.tables.rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE dedupe_key = ?", [dedupe_key])
                if rows:
                    return Job.from_dict(rows[0]), False
            rows = self.tables.rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE subject = ? AND inputs = ? AND state IN "
                              "('queued', 'running') ORDER BY queued_at LIMIT 1", [subject, inputs])
            if rows:
                return Job.from_dict(rows[0]), False
            job_id = uuid.uuid4().hex[:12]
            now = self.tables.now_ns()
            current = self.models.current(subject, inputs)
            self.tables.execute(
                "INSERT INTO training_jobs (job_id, subject, inputs, trigger_kind, reason, dedupe_key, state, requested_by, "
                "parameters, queued_at, current_version) VALUES (?, ?, ?, ?, ?, ?, 'queued', ?, ?, make_timestamptz(?), ?)",
                [job_id, subject, inputs, trigger, str(reason), dedupe_key, str(requested_by), to_json(parameters or {}),
                 us(now), current.model_version if current else None],
            )
            self.log(job_id, f"queued ({trigger}): {reason}; requested by {requested_by}")
            return self.job(job_id), True

    def job(self, job_id: str) -> Job:
        rows = self.tables.rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE job_id = ?", [job_id])
        if not rows:
            raise RegistryError(f"no training job {job_id!r} (see `neurogaze models jobs`)")
        return Job.from_dict(rows[0])

    def jobs(self, subject: str | None = None, state: str | None = None, limit: int = 50) -> list[Job]:
        """Jobs, newest first."""
        if state is not None and state not in JOB_STATES:
            raise RegistryError(f"a job state is one of {', '.join(JOB_STATES)}, got {state!r}")
        rows = self.tables.rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE (? IS NULL OR subject = ?) AND (? IS NULL OR state = ?) "
                          "ORDER BY queued_at DESC, job_id LIMIT ?", [subject, subject, state, state, int(limit)])
        return [Job.from_dict(r) for r in rows]

    def queued_jobs(self) -> list[Job]:
        """Jobs waiting for a trainer, oldest first."""
        rows = self.tables.rows(f"SELECT {_JOB_COLUMNS} FROM training_jobs WHERE state = 'queued' ORDER BY queued_at, job_id")
        return [Job.from_dict(r) for r in rows]

    def claim(self, job_id: str, trainer: str) -> Job | None:
        """Move a queued job to ``running`` for ``trainer``; None if it is not queued any more.

        The compare-and-set that makes a job run once, however many trainers are offered it.
        """
        self.tables.require_writable()
        with self.tables.lock:
            job = self.job(job_id)
            if job.state != "queued":
                return None
            self.tables.execute("UPDATE training_jobs SET state = 'running', trainer = ?, started_at = make_timestamptz(?) "
                          "WHERE job_id = ? AND state = 'queued'", [trainer, us(self.tables.now_ns()), job_id])
            self.log(job_id, f"running on {trainer}")
            return self.job(job_id)

    def log(self, job_id: str, message: str, level: str = "info") -> None:
        """Append one line to a job's log."""
        self.tables.require_writable()
        if level not in ("debug", "info", "warning", "error"):
            raise RegistryError(f"a log level is debug, info, warning or error, got {level!r}")
        with self.tables.lock:
            seq = self.tables.rows("SELECT coalesce(max(seq), 0) + 1 AS seq FROM training_job_log WHERE job_id = ?", [job_id])[0]["seq"]
            self.tables.execute("INSERT INTO training_job_log VALUES (?, ?, make_timestamptz(?), ?, ?)",
                          [job_id, int(seq), us(self.tables.now_ns()), level, str(message)])

    def job_log(self, job_id: str) -> list[dict[str, Any]]:
        """A job's log lines ``{"seq", "logged_ns", "level", "message"}``, in order."""
        return self.tables.rows("SELECT seq, epoch_ns(logged_at) AS logged_ns, level, message FROM training_job_log "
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
        self.tables.require_writable()
        if state not in ("done", "failed"):
            raise RegistryError(f"a job ends as done or failed, got {state!r}")
        if state == "done" and outcome not in OUTCOMES:
            raise RegistryError(f"a done job's outcome is one of {', '.join(OUTCOMES)}, got {outcome!r}")
        with self.tables.lock:
            job = self.job(job_id)
            if job.finished:
                raise RegistryError(f"job {job_id} already ended ({job.state})")
            if job.state == "running" and trainer is not None and job.trainer != trainer:
                raise RegistryError(f"job {job_id} runs on {job.trainer}, not {trainer}")
            if job.state == "queued" and state == "done":
                raise RegistryError(f"job {job_id} never ran; it can only be failed (cancelled)")
            now = self.tables.now_ns()
            seconds = None if job.started_ns is None else (now - job.started_ns) / 1e9
            cur = job.current_version if current_version is ... else current_version
            self.tables.execute(
                "UPDATE training_jobs SET state = ?, outcome = ?, error = ?, finished_at = make_timestamptz(?), seconds = ?, "
                "candidate_version = ?, current_version = ?, current_cc = ?, candidate_cc = ?, training_sessions = ?, "
                "holdout_sessions = ?, detail = ? WHERE job_id = ?",
                [state, outcome if state == "done" else None, error, us(now), seconds, candidate_version, cur,
                 clean(current_cc), clean(candidate_cc), list(training_sessions), list(holdout_sessions),
                 to_json(detail or {}), job_id],
            )
            self.log(job_id, f"{state}: {outcome}" if state == "done" else f"failed: {error}",
                     "info" if state == "done" else "error")
            return self.job(job_id)

    def fail_running(self, trainer: str, reason: str) -> list[str]:
        """Fail every job running on ``trainer`` (it went away); returns their ids."""
        self.tables.require_writable()
        with self.tables.lock:
            ids = [r["job_id"] for r in self.tables.rows("SELECT job_id FROM training_jobs WHERE state = 'running' AND trainer = ?",
                                                   [trainer])]
            for job_id in ids:
                self.finish(job_id, "failed", error=reason)
            return ids
