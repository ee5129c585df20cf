"""The synthetic data through the paper's decoder: neither hopeless nor trivially perfect.

Small on purpose (2 x 30 s training, 20 s test, EEG written at 500 Hz); the full table of Tables I-II
analogues is ``benchmarks/synthetic_quality.py``.
"""

from __future__ import annotations

import numpy as np
import pytest

from services.cli.offline import evaluate_files, fit_files
from shared.io.edf import SignalRecording, write_signals
from shared.io.positions import write_positions
from shared.io.recording import align_positions, load_positions, load_signals
from shared.metrics import axis_metrics
from shared.pipeline import FeatureExtractor, filter_positions
from shared.synthetic import SubjectConfig, SyntheticSubject


def _write(folder, name, seed, seconds, month=0.0):
    cfg = SubjectConfig(seed=seed, experiment="I", month=month, eeg_rate=500.0)
    rec = SyntheticSubject(cfg).record(seconds)
    eeg, pos = folder / f"{name}.bdf", folder / f"{name}.csv"
    write_signals(eeg, SignalRecording(rec.eeg, list(rec.eeg_labels), 500.0, status=rec.status))
    write_positions(pos, rec.tracker_t, rec.tracker_xyz)
    return str(eeg), str(pos)


def _readout(model, train, test):
    def prep(sig, pos):
        rec = load_signals(sig, "eeg", needed=model.channels)
        W = FeatureExtractor(model).referenced(rec.signals)[:, list(model.selected)]
        return W, filter_positions(align_positions(load_positions(pos), rec, pos))

    parts = [prep(*p) for p in train]
    A = np.vstack([W[1000:] for W, _ in parts])
    coef = np.linalg.lstsq(np.column_stack([A, np.ones(len(A))]), np.vstack([Z[1000:] for _, Z in parts]), rcond=None)[0]
    W, Z = prep(*test)
    return axis_metrics(Z, np.column_stack([W, np.ones(len(W))]) @ coef)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("quality")
    return {"train": [_write(d, "tr1", 101, 30.0), _write(d, "tr2", 102, 30.0)],
            "test0": _write(d, "te0", 103, 20.0), "test2": _write(d, "te2", 104, 20.0, month=2.0)}


def test_experiment_one_decodes_in_a_plausible_range(files):
    model = fit_files(files["train"])
    r = evaluate_files(model, *files["test0"])
    cc = np.array([r["cc"][a] for a in "xyz"])
    rmse = np.array([r["rmse_cm"][a] for a in "xyz"])
    assert cc.mean() > 0.4, r  # not hopeless
    assert cc.max() < 0.99 and rmse.min() > 1.0, r  # not trivially perfect
    assert rmse.max() < 25.0, r
    # what the signals carry, read out linearly from the same preprocessed channels (0.80 at least
    # before the electrode random walk of issue 15; with its default 5 uV/sqrt(s) y reads out at 0.64)
    ls = _readout(model, files["train"], files["test0"])
    ls_cc = np.array([ls["cc"][a] for a in "xyz"])
    assert 0.6 < ls_cc.min() and ls_cc.max() < 0.99, ls
    # two months later, the cap put on again: the EEG still decodes
    ls2 = _readout(model, files["train"], files["test2"])
    assert min(ls2["cc"].values()) > 0.6, ls2
