"""``neurogaze simulate-subject``: the files a lab would have, readable by the project's readers."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from services.cli import main
from shared.anchors import DriftCheck, read_anchors
from shared.io.edf import BIOSEMI_32, read_signals
from shared.io.positions import read_positions
from shared.synthetic import EMG_LABELS
from shared.synthetic import real_background as rb
from shared.synthetic.subject import ELECTRODE_WALK_UV_PER_SQRT_S, TRACKER_NOISE_M

REPO = Path(__file__).resolve().parents[3]


def _dwell(t: np.ndarray, c: DriftCheck) -> np.ndarray:
    return (t >= c.dwell_from_s) & (t <= c.dwell_to_s)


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


def test_simulate_subject_with_drift_checks_writes_their_anchors(tmp_path, capsys):
    out = tmp_path / "rec"
    assert main(["simulate-subject", "--out", str(out), "--seed", "5", "--experiment", "I*", "--seconds", "17",
                 "--eeg-rate", "500", "--drift-check-every", "5", "--electrode-walk", "10"]) == 0
    assert "anchors.csv" in capsys.readouterr().out
    meta = json.loads((out / "subject.json").read_text())
    assert meta["files"]["anchors"] == "anchors.csv" and meta["electrode_walk_uv_per_sqrt_s"] == 10.0
    checks = meta["drift_checks"]
    assert [c["move_from_s"] for c in checks] == [5.0, 10.0, 15.0]
    anchors = read_anchors(out / "anchors.csv")
    assert len(anchors) == 3 * 350  # 0.7 s of settled dwell at 500 Hz each
    pos = read_positions(out / "positions.csv")
    for c in checks:
        assert c["move_from_s"] < c["dwell_from_s"] < c["anchor_from_s"] < c["dwell_to_s"]
        rows = (anchors.t >= c["anchor_from_s"] - 1e-9) & (anchors.t <= c["dwell_to_s"])
        assert rows.sum() == 350
        np.testing.assert_allclose(anchors.xyz[rows], np.tile(c["point"], (350, 1)))
        m = _dwell(pos.t, DriftCheck(tuple(c["point"]), c["move_from_s"], c["dwell_from_s"], c["dwell_to_s"],
                                     c["anchor_from_s"]))
        assert np.abs(pos.xyz[m] - c["point"]).max() < 5 * TRACKER_NOISE_M
    in_dwell = np.zeros(len(anchors), dtype=bool)
    for c in checks:
        in_dwell |= (anchors.t >= c["dwell_from_s"]) & (anchors.t <= c["dwell_to_s"])
    assert in_dwell.all()
    # without the option: no anchors, the default walk, no checks
    assert main(["simulate-subject", "--out", str(tmp_path / "plain"), "--seconds", "2", "--eeg-rate", "500"]) == 0
    plain = json.loads((tmp_path / "plain" / "subject.json").read_text())
    assert "anchors" not in plain["files"] and plain["drift_checks"] == []
    assert plain["electrode_walk_uv_per_sqrt_s"] == ELECTRODE_WALK_UV_PER_SQRT_S


@pytest.mark.parametrize("argv, message", [
    (["--drift-check-every", "1"], "leave no time between them"),
    (["--drift-check-every", "-5"], "--drift-check-every must be a positive number"),
    (["--electrode-walk", "-1"], "--electrode-walk must be a non-negative number"),
])
def test_bad_drift_options_give_one_clear_line(tmp_path, capsys, argv, message):
    assert main(["simulate-subject", "--out", str(tmp_path / "x"), "--seconds", "5"] + argv) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and err.count("\n") == 1


def test_simulate_subject_real_background_flag(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    args = [sys.executable, "-m", "services.cli", "simulate-subject", "--seed", "2", "--seconds", "3", "--eeg-rate", "500",
            "--experiment", "II"]
    for name, extra in (("plain", []), ("real", ["--real-background"])):
        done = subprocess.run(args + ["--out", str(tmp_path / name)] + extra, env=env, cwd=REPO,
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
    plain, real = (read_signals(tmp_path / n / "eeg.bdf") for n in ("plain", "real"))
    changed = {plain.labels[i] for i in np.flatnonzero(np.any(real.data != plain.data, axis=0))}
    assert changed == set(rb.SAMPLE_LABELS)
    meta = json.loads((tmp_path / "real" / "subject.json").read_text())
    assert meta["real_background"]["channels"] == list(rb.SAMPLE_LABELS)
    assert json.loads((tmp_path / "plain" / "subject.json").read_text())["real_background"] is None
