"""The paper's study: plan, sessions, Tables I and II (``neurogaze study`` end to end: tests/services/cli/test_study.py)."""

from __future__ import annotations

import csv
import io
from dataclasses import replace

import numpy as np
import pytest

from shared.dsp import EEG_RATE
from shared.study import (
    TABLE_COLUMNS,
    StudyPlan,
    StudyResult,
    TrialResult,
    session_windows,
    study_sessions,
    summarise,
    table1,
    table2,
    table_csv,
)

SMALL = dict(trials=1, train_s=20.0, test_s=10.0, eeg_rate=500.0)


def result(subject: str, exp: str, inputs: str, month: float, cc: float, rmse: float, trial: int = 0) -> TrialResult:
    return TrialResult(subject, exp, inputs, trial, month, 0.0, {"x": cc, "y": cc + 0.1, "z": cc - 0.1},
                       {"x": rmse, "y": rmse + 1, "z": rmse + 2}, 3, 3)


def test_the_plan_refuses_what_the_study_cannot_do():
    with pytest.raises(ValueError, match="later one"):
        StudyPlan(months=(0.0,))
    with pytest.raises(ValueError, match="increasing"):
        StudyPlan(months=(2.0, 0.0))
    with pytest.raises(ValueError, match="distinct"):
        StudyPlan(subjects=("A", "A"))
    with pytest.raises(ValueError, match="at least 6 s"):
        StudyPlan(train_s=4.0)
    with pytest.raises(ValueError, match="I and/or II"):
        StudyPlan(experiments=("III",))


def test_sessions_follow_section_iii():
    plan = StudyPlan(subjects=("A", "B"), months=(0.0, 2.0), trials=3)
    sessions = study_sessions(plan)
    # A: I and II three times at month 0, I again at month 2; B also I* (month 0 only).
    by_subject = {s: sorted((x.experiment, x.month) for x in sessions if x.subject == s) for s in ("A", "B")}
    assert by_subject["A"] == sorted([("I", 0.0)] * 3 + [("I", 2.0)] * 3 + [("II", 0.0)] * 3)
    assert by_subject["B"] == sorted(by_subject["A"] + [("I*", 0.0)] * 3)
    assert len({s.session_id for s in sessions}) == len(sessions)
    assert len({s.seed for s in sessions}) == len(sessions)
    # Adding a subject leaves the others' recordings unchanged.
    more = study_sessions(replace(plan, subjects=("A", "B", "C")))
    assert {s for s in sessions} <= set(more)
    windows = session_windows(60.0, 30.0)
    assert [(p, t) for p, t, _, _ in windows] == [("calibration", 1), ("calibration", 2), ("test", 1)]
    assert [(b - a) / EEG_RATE for _, _, a, b in windows] == [30.0, 30.0, 30.0]
    assert all(windows[i][3] < windows[i + 1][2] for i in range(2))  # trials never overlap


def test_tables_are_mean_and_sample_sd_over_trials_and_subjects_in_the_papers_layout():
    plan = StudyPlan(subjects=("A", "B"), months=(0.0, 2.0))
    res = StudyResult(plan, results=[
        result("A", "I", "eeg", 0.0, 0.8, 3.0), result("B", "I", "eeg", 0.0, 0.6, 5.0),
        result("A", "I", "emg", 0.0, 0.7, 6.0), result("B", "I", "emg", 0.0, 0.7, 6.0),
        result("A", "II", "eeg", 0.0, 0.5, 4.0), result("B", "I*", "eeg", 0.0, 0.4, 7.0),
        result("A", "I", "eeg", 2.0, 0.1, 9.0), result("B", "I", "eeg", 2.0, 0.75, 4.0),
        result("B", "I", "emg", 2.0, 0.3, 11.0),
    ])
    t1 = table1(res)
    assert [(r.inputs, r.experiment, r.n) for r in t1] == [("EMG", "I", 2), ("EEG", "I", 2), ("EEG", "II", 1), ("EEG", "I*", 1)]
    eeg = t1[1]
    assert eeg.mean["cc_x"] == pytest.approx(0.7) and eeg.std["cc_x"] == pytest.approx(np.std([0.8, 0.6], ddof=1))
    assert eeg.mean["rmse_z_cm"] == pytest.approx(6.0) and t1[2].std["cc_y"] == 0.0
    t2 = table2(res)  # Subject B only (the paper's Table II), at the last month
    assert [(r.inputs, r.n) for r in t2] == [("EMG", 1), ("EEG", 1)] and t2[1].mean["cc_x"] == pytest.approx(0.75)
    rows = list(csv.DictReader(io.StringIO(table_csv(t1))))
    assert tuple(rows[0]) == TABLE_COLUMNS
    assert TABLE_COLUMNS == ("inputs", "experiment", "cc_x", "cc_x_std", "cc_y", "cc_y_std", "cc_z", "cc_z_std",
                             "rmse_x_cm", "rmse_x_cm_std", "rmse_y_cm", "rmse_y_cm_std", "rmse_z_cm", "rmse_z_cm_std",
                             "lag_x_ms", "lag_x_ms_std", "lag_y_ms", "lag_y_ms_std", "lag_z_ms", "lag_z_ms_std")
    assert rows[1]["inputs"] == "EEG" and rows[1]["experiment"] == "I" and float(rows[1]["cc_x"]) == pytest.approx(0.7)
    assert summarise([], "eeg", "I") is None


