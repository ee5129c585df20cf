"""A recorded session's report from its MCAP file (storage.session_report), the per-minute metrics in
the file and the catalog (``neurogaze lake report`` through the real CLI: tests/services/cli/test_lake_report.py).

Every session here is recorded by the project's :class:`storage.recorder.Recorder` into a real MCAP
file (:func:`tests.storage.lake_helpers.record_test_session`), with the live session's own scoring.
"""

from __future__ import annotations

import numpy as np
import pytest

from shared.metrics import axis_metrics
from shared.pipeline import FilterSpec
from storage.catalog import Catalog
from storage.lake import Lake
from storage.mcap_reader import read_summary, verify_file
from storage.session_report import ReportError, make_session_report, read_test_phase, report_dir, report_html
from tests.shared.test_session_report import png_size
from tests.storage.lake_helpers import report_lake


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    return report_lake(tmp_path_factory.mktemp("lake") / "lake")


def test_the_report_reads_exactly_what_the_live_session_scored(recorded):
    lake, sessions = recorded
    s = sessions["t1"]
    assert verify_file(s.path).per_topic["/anchors"] == 2  # the recorder keeps the drift checks' anchors
    phase = read_test_phase(s.path)
    n = s.score["samples"]
    assert phase.window == (s.first_index, s.first_index + n) and phase.index.size == n
    assert phase.position_filter == FilterSpec(2, 2.5) and phase.model_version == s.version and not phase.notes
    # The same reference and samples as score_test: the metrics agree to the last bit.
    again = axis_metrics(phase.actual_m, phase.decoded_m)
    assert again["cc"] == s.score["cc"] and again["rmse_cm"] == s.score["rmse_cm"]
    assert phase.windows == s.score["window_rmse_cm"] and len(phase.windows) == 3
    assert [(a.first_index, a.end_index, a.point_m) for a in phase.drift_checks] == s.anchors
    assert [a.check_id for a in phase.drift_checks] == [1, 2]
    assert [e["event"] for e in phase.events] == ["SESSION_START", "PHASE_START", "PHASE_END", "SESSION_END"]


def test_the_report_is_written_beside_the_file(recorded):
    lake, sessions = recorded
    s = sessions["t1"]
    html = make_session_report(s.path)
    assert html == report_html(s.path) == s.path.parent / "t1.report" / "report.html"
    assert report_dir(s.path).is_dir() and report_dir(s.path).parent == s.path.parent
    # The report folder is not taken for a session: the lake's files are the four recordings.
    assert sorted(p.name for p in lake.files()) == ["c1.mcap", "t1.mcap", "t2.mcap", "t3.mcap"]
    page = html.read_text()
    assert "<h1>Session t1</h1>" in page and "order 2 at 2.5 Hz" in page
    for w in s.score["window_rmse_cm"]:
        assert f"<td>{w['start_s']:.1f}</td><td>{w['end_s']:.1f}</td><td>{w['samples']}</td>" \
               f"<td>{w['rmse_cm']['x']:.2f}</td>" in page
    assert page.count("<tr><td>1</td><td>5.0</td><td>7.0</td>") == 1  # drift check 1 at 5-7 s of the phase
    for name in ("positions.png", "window_rmse.png"):
        png_size(html.parent / name)


def test_older_files_and_sessions_without_ground_truth_still_get_a_report(recorded, tmp_path):
    lake, sessions = recorded
    # No index window or per-minute RMSE in the event: the events' sample indices bound the phase
    # (PHASE_END comes 40 samples after the last), and the report computes the windows itself.
    phase = read_test_phase(sessions["t2"].path)
    n = sessions["t2"].score["samples"]
    assert phase.window[0] == sessions["t2"].first_index - 24 and phase.index.size == n and phase.windows is None
    page = make_session_report(sessions["t2"].path, tmp_path / "t2").read_text()
    assert "computed here" in page and "<td>0</td><td>0.0</td><td>12.0</td><td>6000</td>" in page
    phase = read_test_phase(sessions["t3"].path)
    assert phase.actual_m is None and phase.index.size == 3000 and "no ground truth" in phase.notes[0]
    assert "No ground truth" in make_session_report(sessions["t3"].path, tmp_path / "t3").read_text()
    with pytest.raises(ReportError, match="session c1 .* has no test phase"):
        read_test_phase(sessions["c1"].path)


def test_the_file_and_the_catalog_keep_the_rmse_per_minute(recorded, tmp_path):
    lake, sessions = recorded
    records = read_summary(sessions["t1"].path).records("window_evaluation")
    windows = sessions["t1"].score["window_rmse_cm"]
    assert [r["window"] for r in records] == ["0", "1", "2"]
    assert [float(r["rmse_m_y"]) for r in records] == [w["rmse_cm"]["y"] / 100 for w in windows]
    assert read_summary(sessions["t2"].path).records("window_evaluation") == []  # no detail, no rows: fine
    copy = Lake(lake.root, tmp_path / "catalog.duckdb")
    with Catalog(copy.catalog) as catalog:
        assert catalog.index(copy).errors == []
        rows = catalog.query("SELECT session_id, phase, trial, model_version, window_index, start_s, end_s, samples, "
                             "rmse_m FROM window_evaluations WHERE axis = 'x' ORDER BY session_id, window_index").rows
        assert rows == [["t1", "test", 0, sessions["t1"].version, k, w["start_s"], w["end_s"], w["samples"],
                         pytest.approx(w["rmse_cm"]["x"] / 100, rel=1e-12)] for k, w in enumerate(windows)]
        # The drift within the session is visible: every axis's RMSE grows window by window.
        growth = catalog.query("SELECT axis, list(rmse_m ORDER BY window_index) FROM window_evaluations "
                               "GROUP BY axis ORDER BY axis").rows
        assert [r[0] for r in growth] == ["x", "y", "z"] and all(np.all(np.diff(r[1]) > 0) for r in growth)
        before = catalog.query("SELECT * FROM window_evaluations ORDER BY ALL").rows
        assert catalog.index(copy, rebuild=True).indexed == 4
        assert catalog.query("SELECT * FROM window_evaluations ORDER BY ALL").rows == before
