"""Lakes for the registry and trainer tests: subject B's sessions months apart, and models fitted on them.

Sessions are the synthetic subject's, recorded through the recorder's logic
(:mod:`storage.synthetic_sessions`): a calibration phase of two 20 s trials and a
15 s test, at month 0 and month 2 (the cap put on again).  Models are fitted the way a trainer does
(:mod:`storage.retraining`, :mod:`services.trainer.training`); a *weak* model keeps one principal component (``variance=0.3``), which
on these sessions scores far below the paper's defaults (held-out CC about 0.5 against 0.8), so a
comparison between the two is decided by the data, not by chance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.trainer.training import fit_candidate
from shared.model_file import dumps_model, loads_model
from shared.study import score_test_phase
from storage.catalog import Catalog
from storage.lake import Lake
from storage.registry import Registry
from storage.retraining import RetrainOptions, load_segments, pipeline_config, plan_training, subject_sessions
from storage.synthetic_sessions import SessionSpec, record_recording, synthetic_recording

__all__ = ["T0", "DAY_NS", "WEAK", "make_lake", "fit_on", "add_session"]

T0 = 1_767_225_600 * 10**9  # 2026-01-01 UTC
DAY_NS = 86_400 * 10**9
#: A deliberately weak fit (one principal component), unled: the trainer tests need its candidate
#: scored (and found worse), and on these 20 s calibrations the default lead (``--lead-ms auto``)
#: takes its held-out CC on y to 0.19, under the acceptance rule's floor of 0.2.
WEAK = {"variance": 0.3, "lead": "fixed"}


def add_session(lake: Lake, session_id: str, subject: str = "B", *, month: float = 0.0, seed: int = 11,
                day: int = 0, model_payload: bytes | None = None, experiment: str = "I") -> Path:
    """Record one synthetic session of ``subject`` ``day`` days after 2026-01-01; with ``model_payload``,
    one that decoded with that model (its test-phase metrics filed as a live session files them)."""
    spec = SessionSpec(session_id, subject, experiment, month, seed, start_ns=T0 + day * DAY_NS,
                       calibration_s=40.0, test_s=15.0)
    rec = synthetic_recording(spec)
    metrics = None
    if model_payload is not None:
        metrics = score_test_phase(loads_model(model_payload), rec, spec.calibration_s, spec.test_s, spec.gap_s)
    return record_recording(lake, spec, rec, model_payload=model_payload, test_metrics=metrics)


def make_lake(root: Path, subjects: tuple[str, ...] = ("B",)) -> Lake:
    """A lake with sessions ``<S>-m0`` (day 0, month 0) and ``<S>-m2`` (day 61, month 2) per subject, indexed."""
    lake = Lake(root)
    for k, subject in enumerate(subjects):
        add_session(lake, f"{subject}-m0", subject, month=0.0, seed=11 + 10 * k, day=0)
        add_session(lake, f"{subject}-m2", subject, month=2.0, seed=12 + 10 * k, day=61)
    with Catalog(lake.catalog) as catalog:
        catalog.index(lake)
    return lake


def fit_on(registry: Registry, lake: Lake, subject: str, session: str, hyper: dict[str, Any] | None = None,
           inputs: str = "eeg") -> bytes:
    """The model file (bytes) fitted on ``session``'s calibration with ``hyper``."""
    sessions = subject_sessions(registry.sql, subject)
    plan = plan_training(sessions, subject, inputs, RetrainOptions(), training_sessions=[session])
    data = load_segments(lake, {s.session_id: s for s in sessions}, plan.training, inputs)
    # A fixture may want a deliberately weak model (a current model the trainer should beat): the
    # acceptance rule of issue 15 would refuse some, so the fixture fits without it.
    model = fit_candidate(data, pipeline_config(inputs, hyper), provenance={"subject": subject, "session": session},
                          acceptance=None)
    return dumps_model(model).encode()
