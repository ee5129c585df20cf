"""``neurogaze study``: both tables, the figures and the report end to end, and bad input in one line."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from services.cli import main
from shared.study import TABLE_COLUMNS


def test_neurogaze_study_writes_both_tables_figures_and_report(tmp_path, capsys):
    out = tmp_path / "study"
    code = main(["study", "--subjects", "A", "B", "--months", "0", "2", "--out", str(out), "--trials", "1",
                 "--train-seconds", "20", "--test-seconds", "10", "--eeg-rate", "500", "--quiet", "--json"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    for name in ("table1.csv", "table2.csv", "fig3.png", "drift.png", "report.html", "results.json"):
        assert (out / name).is_file(), name
    for name in ("fig3.png", "drift.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "table1.csv") as f:
        t1 = list(csv.DictReader(f))
    with open(out / "table2.csv") as f:
        t2 = list(csv.DictReader(f))
    assert [(r["inputs"], r["experiment"]) for r in t1] == [("EMG", "I"), ("EEG", "I"), ("EEG", "II"), ("EEG", "I*")]
    assert [(r["inputs"], r["experiment"]) for r in t2] == [("EMG", "I"), ("EEG", "I")]
    for row in t1 + t2:
        assert tuple(row) == TABLE_COLUMNS
        for ax in "xyz":
            assert -1.0 <= float(row[f"cc_{ax}"]) <= 1.0 and float(row[f"cc_{ax}_std"]) >= 0.0
            assert 0.0 < float(row[f"rmse_{ax}_cm"]) < 100.0 and float(row[f"rmse_{ax}_cm_std"]) >= 0.0
            assert -300.0 <= float(row[f"lag_{ax}_ms"]) <= 600.0 and float(row[f"lag_{ax}_ms_std"]) >= 0.0
    # EEG at month 0 tracks the target (a positive correlation on average), as the paper's Table I says.
    eeg = next(r for r in t1 if (r["inputs"], r["experiment"]) == ("EEG", "I"))
    assert np.mean([float(eeg[f"cc_{ax}"]) for ax in "xyz"]) > 0.2
    page = (out / "report.html").read_text()
    assert "Table I" in page and "Table II" in page and "fig3.png" in page and "(paper)" in page
    tests = json.loads((out / "results.json").read_text())["tests"]
    assert len(tests) == summary["fits"] + 4  # each Experiment I model is also tested at month 2 (A and B, EEG and EMG)
    assert summary["table1"][1]["cc_x"] == pytest.approx(float(eeg["cc_x"]))


def test_neurogaze_study_bad_input_is_one_line(tmp_path, capsys):
    code = main(["study", "--subjects", "A", "--months", "0", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and "later one" in err and "Traceback" not in err
    code = main(["study", "--subjects", "../x", "--months", "0", "2", "--out", str(tmp_path)])
    assert code == 2 and "subject must be" in capsys.readouterr().err
