"""``neurogaze simulate-subject``: the files a lab would have, readable by the project's readers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.cli import main
from shared.io.edf import BIOSEMI_32, read_signals
from shared.io.positions import read_positions
from shared.synthetic import EMG_LABELS


def test_simulate_subject_writes_eeg_emg_positions_and_parameters(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["simulate-subject", "--out", str(out), "--seed", "3", "--experiment", "I", "--seconds", "4",
                 "--month", "2", "--subject", "B"]) == 0
    assert "eeg.bdf" in capsys.readouterr().out
    eeg = read_signals(out / "eeg.bdf")
    assert eeg.labels == list(BIOSEMI_32) and eeg.rate == 2048.0 and eeg.n_samples == 4 * 2048
    assert eeg.status is not None and np.all(eeg.status & (1 << 20))
    assert 1000 < np.median(np.abs(eeg.data.mean(axis=0))) < 45_500  # raw offsets, uV
    emg = read_signals(out / "emg.bdf")
    assert emg.labels == list(EMG_LABELS) and emg.rate == 1000.0
    pos = read_positions(out / "positions.csv")
    np.testing.assert_allclose(np.diff(pos.t), 1 / 240.0, atol=1e-12)
    assert pos.t[0] == 0.0 and pos.xyz.shape == (960, 3)
    meta = json.loads((out / "subject.json").read_text())
    assert meta["subject"] == "B" and meta["month"] == 2.0 and meta["experiment"] == "I" and meta["ground_truth"]
    assert meta["files"] == {"eeg": "eeg.bdf", "emg": "emg.bdf", "positions": "positions.csv"}


def test_experiments_without_arm_motion_or_ground_truth(tmp_path):
    assert main(["simulate-subject", "--out", str(tmp_path / "ii"), "--experiment", "II", "--seconds", "2",
                 "--eeg-rate", "500"]) == 0
    assert sorted(p.name for p in (tmp_path / "ii").iterdir()) == ["eeg.bdf", "positions.csv", "subject.json"]
    assert read_signals(tmp_path / "ii" / "eeg.bdf").rate == 500.0
    assert main(["simulate-subject", "--out", str(tmp_path / "iii"), "--experiment", "III", "--seconds", "2"]) == 0
    names = sorted(p.name for p in (tmp_path / "iii").iterdir())
    assert names == ["eeg.bdf", "intended_target.csv", "subject.json"]
    meta = json.loads((tmp_path / "iii" / "subject.json").read_text())
    assert meta["ground_truth"] is False and meta["files"]["intended_target"] == "intended_target.csv"


@pytest.mark.parametrize("argv, message", [
    (["--experiment", "IV"], "unknown experiment 'IV'"),
    (["--seconds", "0"], "--seconds must be a positive number"),
    (["--eeg-rate", "250"], "eeg_rate must be at least 500 Hz"),
    (["--month", "nan"], "month must be a finite number"),
])
def test_bad_arguments_give_one_clear_line(tmp_path, capsys, argv, message):
    assert main(["simulate-subject", "--out", str(tmp_path / "x")] + argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1


def test_out_must_be_a_folder(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["simulate-subject", "--out", str(f), "--seconds", "1"]) == 2
    assert "is not a folder" in capsys.readouterr().err
