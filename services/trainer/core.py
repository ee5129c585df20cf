"""What a trainer does, apart from the bus: check the schedule and drift, and run one retraining job.

:class:`TrainerCore` works against a registry API: the :class:`storage.registry.Registry` itself
(in-process, as in the tests) or :class:`storage.registry.client.RegistryClient` (over Zenoh, as in
the service); both have the same methods.  Time comes from an injectable ``clock`` (seconds since the
epoch), so the schedule is tested by driving the clock, not by waiting.

A job (:meth:`TrainerCore.run_job`):

1. plans its data (:func:`storage.retraining.plan_training`): the calibration trials of the subject's
   newest sessions train, the test phases of the newest sessions judge;
2. fits the candidate with the job's hyper-parameters (Section II of the paper,
   :func:`services.trainer.training.fit_candidate`);
3. scores the candidate and the current model on the held-out test phases (eqs. 26-27);
4. registers the candidate, whatever the outcome (the registry keeps every fitted model);
5. promotes it only if it beats the current model (:func:`services.trainer.policy.promotion_decision`),
   and only if the current model is still the one it was compared with;
6. ends the job ``done`` with the outcome, or ``failed`` with the error: a failed job changes nothing.
"""

from __future__ import annotations

import json
import math
import os
import re
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.trainer.policy import CronSchedule, Decision, DriftPolicy, PromotionPolicy, drift_decision, promotion_decision
from shared.live.models import model_version
from shared.metrics import AXES
from shared.model_file import dumps_model, loads_model
from shared.pipeline import AcceptanceRule
from storage.lake import Lake
from storage.registry import INPUTS, Job, ModelEntry, PromotionConflict, mean_metrics
from services.trainer.training import CandidateRefused, fit_candidate, score_model
from storage.retraining import (
    RetrainError,
    RetrainOptions,
    SessionInfo,
    load_segments,
    pipeline_config,
    plan_training,
    subject_sessions,
)

__all__ = ["TrainerOptions", "TrainerCore", "score_rows", "default_name"]


@dataclass(frozen=True)
class TrainerOptions:
    """A trainer's settings (the ``[trainer]`` section; see ``shared/service/defaults.toml``)."""

    schedule: str = ""
    subjects: tuple[str, ...] = ()
    inputs: tuple[str, ...] = ("eeg",)
    drift: DriftPolicy = field(default_factory=DriftPolicy)
    promotion: PromotionPolicy = field(default_factory=PromotionPolicy)
    retrain: RetrainOptions = field(default_factory=RetrainOptions)
    hyperparameters: dict[str, Any] = field(default_factory=dict)
    #: The rule `fit` and `session` obey (issue 15): a candidate it refuses ends its job as refused.
    acceptance: AcceptanceRule = field(default_factory=AcceptanceRule)

    def __post_init__(self) -> None:
        for inputs in self.inputs:
            if inputs not in INPUTS:
                raise ValueError(f"trainer inputs are {' and/or '.join(INPUTS)}, got {inputs!r}")
        if self.schedule:
            CronSchedule(self.schedule)  # refuse a bad expression at start, not at the first slot
        pipeline_config("eeg", self.hyperparameters)

    @classmethod
    def from_section(cls, section: dict[str, Any]) -> TrainerOptions:
        """Options from a ``[trainer]`` table (ValueError naming a bad key)."""
        hyper = section.get("hyperparameters") or ""
        try:
            parsed = json.loads(hyper) if isinstance(hyper, str) and hyper.strip() else (hyper or {})
        except ValueError:
            raise ValueError(f"trainer.hyperparameters must be a JSON object such as {{\"order\": 3}}, got {hyper!r}") from None
        if not isinstance(parsed, dict):
            raise ValueError(f"trainer.hyperparameters must be a JSON object, got {hyper!r}")
        return cls(
            schedule=str(section.get("schedule", "")),
            subjects=tuple(section.get("subjects") or ()),
            inputs=tuple(section.get("inputs") or ("eeg",)),
            drift=DriftPolicy(float(section["drift_cc"]), float(section["drift_margin"]), int(section["drift_sessions"])),
            promotion=PromotionPolicy(float(section["min_gain"]), float(section["min_cc"])),
            retrain=RetrainOptions(int(section["train_sessions"]), int(section["holdout_sessions"]),
                                   tuple(section.get("experiments") or ("I", "I*", "II"))),
            hyperparameters=parsed,
        )


def score_rows(version: str, scores: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per-segment scores (:func:`services.trainer.training.score_model`) as ``model_scores`` rows."""
    return [{"model_version": version, "session_id": s["session_id"], "phase": s["phase"], "trial": s["trial"],
             "axis": ax, "cc": s["cc"][ax], "rmse_m": s["rmse_cm"][ax] / 100.0} for s in scores for ax in AXES]


def _cc_mean(summary: dict[str, Any] | None) -> float | None:
    if summary is None:
        return None
    value = summary.get("cc_mean")
    return float(value) if value is not None and math.isfinite(value) else None


class TrainerCore:
    """A trainer's logic (see the module docstring).

    Parameters
    ----------
    name
        The trainer's service name (recorded as who ran a job and who asked for it).
    api
        The registry: :class:`storage.registry.Registry` or :class:`storage.registry.client.RegistryClient`.
    lake
        The lake whose session files the jobs read (the same folder as the catalog owner's).
    options
        What to watch and how to decide.
    clock
        Seconds since the epoch (``time.time`` by default).
    log
        A ``logging.Logger``-like object for the trainer's own log, or None.
    """

    def __init__(self, name: str, api: Any, lake: Lake, options: TrainerOptions, *,
                 clock: Callable[[], float] = time.time, log: Any = None) -> None:
        self.name = name
        self.api = api
        self.lake = lake
        self.options = options
        self.clock = clock
        self.log = log
        self.schedule = CronSchedule(options.schedule) if options.schedule else None
        self._last_check = clock()

    # --- what to watch ------------------------------------------------------------------------------

    def watched(self) -> list[tuple[str, str]]:
        """(subject, inputs) pairs the schedule and drift checks cover."""
        if self.options.subjects:
            return [(s, i) for s in self.options.subjects for i in self.options.inputs]
        return [(s, i) for s, i, _ in self.api.currents()]

    def tick(self) -> list[Job]:
        """One round of checks: schedule slots passed since the last round, then drift; returns the jobs
        this round created (others may have been submitted already by another trainer)."""
        now = self.clock()
        created: list[Job] = []
        if self.schedule is not None:
            slots = self.schedule.due(self._last_check, now)
            for slot in slots:
                for subject, inputs in self.watched():
                    job = self._submit(subject, inputs, "schedule", f"scheduled ({self.options.schedule}) at {slot.isoformat()}",
                                       f"schedule:{subject}:{inputs}:{slot.isoformat()}")
                    if job is not None:
                        created.append(job)
        self._last_check = now
        for subject, inputs in self.watched():
            try:
                job = self.check_drift(subject, inputs)
            except (RetrainError, ValueError) as exc:
                self._note("drift check skipped", subject=subject, inputs=inputs, reason=str(exc))
                continue
            if job is not None:
                created.append(job)
        return created

    def _submit(self, subject: str, inputs: str, trigger: str, reason: str, dedupe: str | None) -> Job | None:
        job, was_created = self.api.submit(subject, inputs, trigger, reason, requested_by=self.name, dedupe_key=dedupe)
        if was_created:
            self._note("job submitted", job=job.job_id, subject=subject, inputs=inputs, trigger=trigger, reason=reason)
            return job
        return None

    def _note(self, message: str, **extra: Any) -> None:
        if self.log is not None:
            self.log.info(message, extra=extra)

    # --- drift --------------------------------------------------------------------------------------

    def recent_scores(self, entry: ModelEntry, sessions: Sequence[SessionInfo]) -> tuple[float | None, list[str]]:
        """The current model's mean CC over its newest ``drift.sessions`` scored sessions, and their ids.

        Sessions with a test phase that the model has no score for yet (no live evaluation, no earlier
        monitoring) are scored here first, and the scores recorded (role ``monitor``).
        """
        opts = self.options
        tested = [s for s in sessions if s.experiment in opts.retrain.experiments and s.has(entry.inputs) and s.segments("test")]
        recent = tested[-opts.drift.sessions:]
        if not recent:
            return None, []
        ids = [s.session_id for s in recent]
        rows = self.api.sql("SELECT session_id, avg(cc) AS cc FROM model_session_scores WHERE model_version = ? "
                            "AND list_contains(?, session_id) AND phase = 'test' GROUP BY session_id",
                            [entry.model_version, ids]).records()
        have = {r["session_id"]: r["cc"] for r in rows}
        missing = [s for s in recent if s.session_id not in have]
        if missing:
            model = loads_model(self.api.model_bytes(entry.model_version))
            by_id = {s.session_id: s for s in sessions}
            segments = [seg for s in missing for seg in s.segments("test")]
            scores = score_model(model, load_segments(self.lake, by_id, segments, entry.inputs))
            self.api.record_scores(score_rows(entry.model_version, scores), role="monitor")
            for sid in {s["session_id"] for s in scores}:
                have[sid] = float(np.nanmean([s["cc"][a] for s in scores if s["session_id"] == sid for a in AXES]))
        values = [have[i] for i in ids if have.get(i) is not None and math.isfinite(have[i])]
        return (float(np.mean(values)) if values else None), ids

    def check_drift(self, subject: str, inputs: str) -> Job | None:
        """Submit a drift job for ``subject`` if its current model has drifted; returns it if created."""
        entry = self.api.current(subject, inputs)
        if entry is None:
            return None
        sessions = subject_sessions(self.api.sql, subject)
        recent, ids = self.recent_scores(entry, sessions)
        decision = drift_decision(recent, entry.validation_cc, self.options.drift)
        if not decision.yes:
            return None
        # One job per (model, newest session): noticed again by this or another trainer, it is not repeated.
        return self._submit(subject, inputs, "drift", f"model {entry.model_version}: {decision.reason}",
                            f"drift:{subject}:{inputs}:{entry.model_version}:{ids[-1]}")

    # --- a job --------------------------------------------------------------------------------------

    def run_job(self, job: Job) -> Job:
        """Run a job this trainer has claimed (it is ``running`` under this trainer's name); returns it ended."""
        started = time.perf_counter()
        timings: dict[str, float] = {}
        say = lambda text, level="info": self.api.log(job.job_id, text, level)  # noqa: E731
        current: ModelEntry | None = None
        try:
            params = job.parameters or {}
            sessions = subject_sessions(self.api.sql, job.subject)
            plan = plan_training(sessions, job.subject, job.inputs, self.options.retrain,
                                 training_sessions=params.get("sessions"))
            say(f"training on {', '.join(plan.training_sessions)} ({len(plan.training)} calibration trials); "
                f"held out: {', '.join(plan.holdout_sessions)} ({len(plan.holdout)} test trials)")
            current = self.api.current(job.subject, job.inputs)
            if (current is not None and job.trigger_kind == "schedule" and not params.get("force")
                    and sorted(plan.training_sessions) == sorted(current.training_sessions)):
                say(f"no session newer than the current model {current.model_version}'s training data; nothing to do")
                return self.api.finish(job.job_id, "done", trainer=self.name, outcome="unchanged",
                                       current_version=current.model_version, training_sessions=plan.training_sessions,
                                       holdout_sessions=plan.holdout_sessions, detail={"seconds": time.perf_counter() - started})
            by_id = {s.session_id: s for s in sessions}
            hyper = {**self.options.hyperparameters, **(params.get("hyperparameters") or {})}
            config = pipeline_config(job.inputs, hyper)
            t = time.perf_counter()
            training = load_segments(self.lake, by_id, plan.training, job.inputs)
            holdout = load_segments(self.lake, by_id, plan.holdout, job.inputs)
            timings["load_s"] = time.perf_counter() - t
            t = time.perf_counter()
            try:
                candidate = fit_candidate(training, config, provenance={
                    "subject": job.subject, "sessions": plan.training_sessions, "job": job.job_id, "trainer": self.name,
                    "session": plan.training_sessions[-1]}, acceptance=self.options.acceptance)
            except CandidateRefused as exc:  # the rule `fit` and `session` obey: not a failure, a refusal
                timings["fit_s"] = time.perf_counter() - t
                say(f"{exc}; keeping the current model", "warning")
                return self.api.finish(
                    job.job_id, "done", trainer=self.name, outcome="refused",
                    current_version=current.model_version if current is not None else None,
                    training_sessions=plan.training_sessions, holdout_sessions=plan.holdout_sessions,
                    detail={"decision": str(exc), "timings": timings})
            timings["fit_s"] = time.perf_counter() - t
            payload = dumps_model(candidate).encode()
            version = model_version(payload)
            say(f"candidate {version}: order {candidate.system.order}, {candidate.pca.n_components} components, "
                f"channels {', '.join(candidate.selected_channels)} (fit in {timings['fit_s']:.2f} s)")
            t = time.perf_counter()
            cand_scores = score_model(candidate, holdout)
            cand = mean_metrics(cand_scores)
            cur = None
            cur_scores: list[dict[str, Any]] = []
            if current is not None:
                try:
                    cur_scores = score_model(loads_model(self.api.model_bytes(current.model_version)), holdout)
                    cur = mean_metrics(cur_scores)
                except RetrainError as exc:
                    say(f"the current model {current.model_version} cannot be scored on the held-out sessions: {exc}", "warning")
            timings["score_s"] = time.perf_counter() - t
            decision: Decision = promotion_decision(_cc_mean(cand), _cc_mean(cur), self.options.promotion,
                                                    has_current=current is not None)
            say(f"held-out CC: candidate {_fmt(cand)}, current {_fmt(cur) if current is not None else '(none)'}; "
                f"{'promote' if decision.yes else 'keep the current model'}: {decision.reason}")
            entry = self.api.register(payload, subject=job.subject, training_sessions=plan.training_sessions,
                                      validation_sessions=plan.holdout_sessions, validation=cand,
                                      hyperparameters={**hyper, "inputs": job.inputs}, job_id=job.job_id, source="trainer")
            self.api.record_scores(score_rows(entry.model_version, cand_scores), role="candidate", job_id=job.job_id)
            if current is not None and cur_scores:
                self.api.record_scores(score_rows(current.model_version, cur_scores), role="current", job_id=job.job_id)
            outcome = "refused"
            if decision.yes:
                try:
                    self.api.promote(entry.model_version, reason=f"job {job.job_id} ({job.trigger_kind}): {decision.reason}",
                                     job_id=job.job_id,
                                     expected_current=current.model_version if current is not None else None)
                    outcome = "promoted"
                except PromotionConflict as exc:
                    say(str(exc), "warning")
                    outcome = "superseded"
            timings["total_s"] = time.perf_counter() - started
            return self.api.finish(
                job.job_id, "done", trainer=self.name, outcome=outcome, candidate_version=entry.model_version,
                current_version=current.model_version if current is not None else None,
                current_cc=_cc_mean(cur), candidate_cc=_cc_mean(cand), training_sessions=plan.training_sessions,
                holdout_sessions=plan.holdout_sessions,
                detail={"decision": decision.reason, "candidate": cand, "current": cur, "timings": timings},
            )
        except Exception as exc:  # a failed job leaves the current model in place; its error is recorded
            error = str(exc) if isinstance(exc, (RetrainError, ValueError)) else f"{type(exc).__name__}: {exc}"
            if self.log is not None and not isinstance(exc, (RetrainError, ValueError)):
                self.log.error("job failed", extra={"job": job.job_id, "trace": traceback.format_exc()})
            try:
                return self.api.finish(job.job_id, "failed", trainer=self.name, error=error,
                                       current_version=current.model_version if current is not None else None,
                                       detail={"timings": timings})
            except Exception:
                raise exc from None


def _fmt(summary: dict[str, Any] | None) -> str:
    if summary is None:
        return "n/a"
    cc = summary["cc"]
    return f"{summary['cc_mean']:.3f} (x {cc['x']:.2f}, y {cc['y']:.2f}, z {cc['z']:.2f})"


def default_name() -> str:
    """``trainer-<host>-<pid>``: unique per process, one key chunk."""
    host = re.sub(r"[^A-Za-z0-9_.\-]", "-", socket.gethostname())[:40] or "host"
    return f"trainer-{host}-{os.getpid()}"

