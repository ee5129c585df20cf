"""`neurogaze fit / evaluate / decode` through the installed console script, on generated files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.recordings import make_recording, write_recording
from shared.io.edf import SignalRecording, read_signals, write_signals
from shared.io.positions import read_positions, write_positions

NEUROGAZE = str(Path(sys.executable).with_name("neurogaze"))


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([NEUROGAZE, *map(str, args)], capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    a = write_recording(d, "train1", 1, seconds=20.0)
    b = write_recording(d, "train2", 2, seconds=20.0)
    c = write_recording(d, "test", 3, seconds=12.0)
    model = d / "model.json"
    r = run("fit", "--train", *a, "--train", *b, "--out", model, "--json")
    assert r.returncode == 0, r.stderr
    return d, a, b, c, model, json.loads(r.stdout)


def test_fit_evaluate_decode_round_trip(files):
    d, a, b, c, model, summary = files
    assert summary["order"] >= 1 and len(summary["channels"]) >= 2
    doc = json.loads(model.read_text())
    assert doc["format"] == "neurogaze-model" and doc["version"] == 2
    assert doc["provenance"]["training"][0]["source_rate_hz"] == 2048.0

    r = run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1], "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {"cc", "rmse_cm", "order", "channels"}
    assert set(out["cc"]) == {"x", "y", "z"} and set(out["rmse_cm"]) == {"x", "y", "z"}
    assert out["order"] == summary["order"] and out["channels"] == summary["channels"]
    assert all(v > 0.8 for v in out["cc"].values()), out
    assert all(0 < v < 5.0 for v in out["rmse_cm"].values()), out

    dec = d / "decoded.csv"
    r = run("decode", "--model", model, "--eeg", c[0], "--out", dec)
    assert r.returncode == 0, r.stderr
    track = read_positions(dec)
    assert track.xyz.shape == (12 * 500, 3)
    assert np.allclose(np.diff(track.t), 1 / 500)

    # The human-readable form carries the same figures.
    r = run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1])
    assert r.returncode == 0 and f"{out['cc']['x']:.3f}" in r.stdout


def test_evaluate_ignores_status_and_extra_channels_and_reordering(files):
    d, _, _, c, model, _ = files
    rec = read_signals(c[0])
    order = list(range(rec.data.shape[1]))[::-1]
    extra = SignalRecording(
        np.column_stack([rec.data[:, order], rec.data[:, 0] * 0 + 123.0 + np.arange(rec.n_samples) % 3]),
        [rec.labels[i] for i in order] + ["EXG1"], rec.rate, status=rec.status,
    )
    shuffled = d / "shuffled.bdf"
    write_signals(shuffled, extra)
    a = json.loads(run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1], "--json").stdout)
    b = json.loads(run("evaluate", "--model", model, "--eeg", shuffled, "--positions", c[1], "--json").stdout)
    # Re-writing requantises the samples (31 nV steps); a wrong channel mapping would move CC by far more.
    assert a["cc"] == pytest.approx(b["cc"], abs=1e-3)


def _assert_one_line_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode != 0
    assert "Traceback" not in r.stderr
    lines = [l for l in r.stderr.splitlines() if l.strip() and "neurogaze" in l]
    assert len(lines) == 1, r.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_bad_inputs_give_one_clear_line(files, tmp_path):
    d, a, b, c, model, _ = files
    # Missing and unreadable files.
    _assert_one_line_error(run("evaluate", "--model", tmp_path / "nope.json", "--eeg", c[0], "--positions", c[1]), "does not exist")
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", tmp_path / "nope.bdf", "--positions", c[1]), "nope.bdf")
    garbage = tmp_path / "garbage.bdf"
    garbage.write_bytes(b"\x00not a bdf" * 100)
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", garbage, "--positions", c[1]), "garbage.bdf")
    truncated = tmp_path / "truncated.bdf"
    truncated.write_bytes(Path(c[0]).read_bytes()[:5000])
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", truncated, "--positions", c[1]), "truncated.bdf")
    # A model of an unknown version.
    doc = json.loads(model.read_text())
    doc["version"] = 3
    future = tmp_path / "future.json"
    future.write_text(json.dumps(doc))
    _assert_one_line_error(run("evaluate", "--model", future, "--eeg", c[0], "--positions", c[1]), "version 3")

    # An EEG file lacking channels the model needs.
    X, labels, tt, tracked = make_recording(3, seconds=12.0)
    keep = [i for i, lab in enumerate(labels) if lab not in (doc["selected_channels"][0], "Cz")]
    short = tmp_path / "missing.bdf"
    write_signals(short, SignalRecording(X[:, keep], [labels[i] for i in keep], 2048.0))
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", short, "--positions", c[1]), "lacks", "Cz")

    # A flat channel.
    flat = X.copy()
    flat[:, 4] = 1000.0
    flat_path = tmp_path / "flat.bdf"
    write_signals(flat_path, SignalRecording(flat, labels, 2048.0))
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", flat_path, "--positions", c[1]), "flat", labels[4])

    # A recording too short for the block rows.
    tiny_sig, tiny_pos = write_recording(tmp_path, "tiny", 9, seconds=2.0)
    _assert_one_line_error(run("fit", "--train", tiny_sig, tiny_pos, "--train", tiny_sig, tiny_pos, "--out", tmp_path / "m.json"), "too short")

    # EEG and positions of different lengths.
    half = tmp_path / "half.csv"
    write_positions(half, tt[: tt.size // 2], tracked[: tt.size // 2])
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", c[0], "--positions", half), "different lengths")

    # A CSV without the header.
    headless = tmp_path / "headless.csv"
    headless.write_text("\n".join(Path(c[1]).read_text().splitlines()[1:]))
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", c[0], "--positions", headless), "header")

    # One training recording only: channel selection needs two.
    _assert_one_line_error(run("fit", "--train", *a, "--out", tmp_path / "m.json"), "two training recordings")
    assert not (tmp_path / "m.json").exists()


def test_fit_refuses_a_runaway_model_in_one_line_unless_forced(files, tmp_path):
    """Issue 15: positions that the EEG does not follow (each recording's tracker swapped with the
    other's) give a model that decodes its held-out recording at chance: refused, one line."""
    d, a, b, c, model, summary = files
    out = tmp_path / "m.json"
    r = run("fit", "--train", a[0], b[1], "--train", b[0], a[1], "--out", out)
    _assert_one_line_error(r, "model refused", "calibrate longer", "not fitted on")
    assert r.returncode == 2 and not out.exists()
    r = run("fit", "--train", a[0], b[1], "--train", b[0], a[1], "--out", out, "--force", "--json")
    assert r.returncode == 0, r.stderr
    assert out.exists() and min(json.loads(r.stdout)["cross_validation"]["cc"]) < 0.2
    # The accepted model of the fixture carries its cross-validation in the file and the summary.
    doc = json.loads(model.read_text())
    cv = doc["cross_validation"]
    assert cv["order"] == summary["order"] and len(cv["cc"]) == 3 and min(cv["cc"]) >= 0.2
    assert summary["cross_validation"]["cc"] == [round(v, 4) for v in cv["cc"]]
    assert doc["config"]["mean_removal"] == "exponential" and doc["config"]["mean_time_constant_s"] == 5.0
    r = run("fit", "--train", *a, "--train", *b, "--out", out, "--mean-removal", "cumulative", "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["config"]["mean_removal"] == "cumulative"
    _assert_one_line_error(run("fit", "--train", *a, "--train", *b, "--out", out, "--mean-time-constant", "0"),
                           "--mean-time-constant")
    # Issue 16: the paper's targets, one flag away, with a lead per axis set from the held-out lag.
    r = run("fit", "--train", *a, "--train", *b, "--out", out, "--targets", "causal", "--lead-ms", "auto", "--json",
            "--force")
    assert r.returncode == 0, r.stderr
    led = json.loads(r.stdout)
    assert (led["targets"], led["lead"], len(led["lead_ms"])) == ("causal", "auto", 3)
    assert led["filter_delay_ms"]["targets"] == pytest.approx([106.09 - v for v in led["lead_ms"]], abs=0.01)
    assert len(led["cross_validation"]["lag_ms"]) == 3
    assert json.loads(out.read_text())["config"]["lead_ms"] == led["lead_ms"]
    for bad in ("soon", "2000"):
        _assert_one_line_error(run("fit", "--train", *a, "--train", *b, "--out", out, "--lead-ms", bad), "--lead-ms")


def test_evaluate_scores_against_the_raw_tracker_by_default_and_reports_the_lag(files, tmp_path):
    """Issue 16: the lag is a metric, and the default reference is the tracker as measured."""
    d, a, b, c, model, summary = files
    raw = json.loads(run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1], "--json").stdout)
    filt = json.loads(run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1], "--json",
                          "--reference", "filtered").stdout)
    assert raw["reference"] == "raw" and filt["reference"] == "filtered"
    assert raw["cc"] != filt["cc"]
    for ax in "xyz":
        assert -300 <= raw["lag_ms"][ax] <= 600 and -300 <= filt["lag_ms"][ax] <= 600
        # the training targets are the tracker delayed by the order-3, 3 Hz low-pass (about 106 ms at
        # DC): against the raw tracker the decoded path lags by about that much more
        assert raw["lag_ms"][ax] > filt["lag_ms"][ax] + 50, (raw["lag_ms"], filt["lag_ms"])
    # The filters' own delays, apart: eq. (1)'s 112.5 ms at DC; the zero-phase targets add none, and
    # the default lead (--lead-ms auto) puts them that much ahead of the hand.
    assert raw["filter_delay_ms"]["signals"] == pytest.approx(112.5, abs=0.1)
    fitted = json.loads(model.read_text())["config"]
    assert fitted["lead"] == "auto" and len(fitted["lead_ms"]) == 3
    assert raw["filter_delay_ms"]["targets"] == [-v for v in fitted["lead_ms"]]
    text = run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1]).stdout
    assert "lag (ms)" in text and "against the raw tracker" in text


def test_evaluate_and_decode_fuse_anchors_and_score_per_window(files, tmp_path):
    d, a, b, c, model, summary = files
    from shared.anchors import Anchors, write_anchors

    truth = read_positions(c[1])
    # Scored against the raw tracker, which the model's zero-phase targets follow without lag, as the
    # anchors do: this is about the anchors, not the lag.
    r = run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1], "--json", "--window", "4")
    assert r.returncode == 0, r.stderr
    plain = json.loads(r.stdout)
    assert plain["anchors"] == 0 and plain["window_s"] == 4.0 and plain["reference"] == "raw"
    assert [w["start_s"] for w in plain["window_rmse_cm"]] == [0.0, 4.0, 8.0]
    assert all(set(w["rmse_cm"]) == {"x", "y", "z"} for w in plain["window_rmse_cm"])
    # A point 30 cm away from where the person looked, for 2 s: the decoded path is pulled toward it.
    k = (truth.t >= 4.0) & (truth.t <= 6.0)
    fake = truth.xyz[k] + np.array([0.3, 0.0, 0.0])
    path = tmp_path / "anchors.csv"
    write_anchors(path, Anchors(truth.t[k], fake, np.full(int(k.sum()), np.nan)))
    r = run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1], "--json", "--anchors", path)
    assert r.returncode == 0, r.stderr
    pulled = json.loads(r.stdout)
    assert pulled["anchors"] == int(k.sum())
    assert pulled["rmse_cm"]["x"] > plain["rmse_cm"]["x"] + 1.0  # anchors moved x ...
    plain_csv, fused_csv = tmp_path / "plain.csv", tmp_path / "fused.csv"
    assert run("decode", "--model", model, "--eeg", c[0], "--out", plain_csv).returncode == 0
    r = run("decode", "--model", model, "--eeg", c[0], "--out", fused_csv, "--anchors", path)
    assert r.returncode == 0, r.stderr
    fused, unfused = read_positions(fused_csv), read_positions(plain_csv)
    # ... while on y and z, where the anchors are the truth, the decoded path is closer to it over the
    # dwell (not necessarily at its end: the truth moves during these 2 s, and the model's own lag
    # error there is read in part as drift).
    dwell = (fused.t >= 4.0) & (fused.t <= 6.0)
    at = np.column_stack([np.interp(fused.t[dwell], truth.t, truth.xyz[:, i]) for i in range(3)])
    for i in (1, 2):
        assert np.abs(fused.xyz[dwell, i] - at[:, i]).mean() <= np.abs(unfused.xyz[dwell, i] - at[:, i]).mean() + 1e-4
    shift = fused.xyz - unfused.xyz
    assert np.all(shift[:2000] == 0) and shift[-1, 0] > 0.01  # nothing before the dwell; kept after it
    assert np.abs(np.diff(shift, axis=0)).max() <= 0.1 / 500 + 1e-12  # no jump: at most 10 cm/s
    # One dwell cannot tell drift from the hold gain, so the default keeps part of the 30 cm as drift;
    # a bias state alone (--anchor-gain-sd 0) reads all of it as drift.
    bias_csv = tmp_path / "bias.csv"
    r = run("decode", "--model", model, "--eeg", c[0], "--out", bias_csv, "--anchors", path, "--anchor-gain-sd", "0")
    assert r.returncode == 0, r.stderr
    bias_only = read_positions(bias_csv).xyz - unfused.xyz
    assert bias_only[-1, 0] > 0.05 and bias_only[-1, 0] > shift[-1, 0] + 0.01
    # A shorter error correlation time counts the dwell as more measurements: the bias state moves further.
    quick_csv = tmp_path / "quick.csv"
    r = run("decode", "--model", model, "--eeg", c[0], "--out", quick_csv, "--anchors", path, "--anchor-gain-sd", "0",
            "--anchor-correlation", "1")
    assert r.returncode == 0, r.stderr
    assert read_positions(quick_csv).xyz[-1, 0] - unfused.xyz[-1, 0] > bias_only[-1, 0] + 0.005
    _assert_one_line_error(run("decode", "--model", model, "--eeg", c[0], "--out", fused_csv, "--anchors", path,
                               "--anchor-correlation", "0"), "--anchor-correlation", "positive")
    bad = tmp_path / "bad.csv"
    bad.write_text("t,x,y,z\n1,0,0\n")
    _assert_one_line_error(run("decode", "--model", model, "--eeg", c[0], "--out", fused_csv, "--anchors", bad),
                           "bad.csv", "3 fields")
    _assert_one_line_error(run("decode", "--model", model, "--eeg", c[0], "--out", fused_csv, "--anchors", path,
                               "--anchor-gain-sd", "-1"), "--anchor-gain-sd", "non-negative")
    _assert_one_line_error(run("evaluate", "--model", model, "--eeg", c[0], "--positions", c[1], "--window", "-1"),
                           "--window")
