"""Decoding over a whole session with electrode drift (issue 15): mean removal, drift checks, short calibrations.

Run: ``.venv/bin/python benchmarks/bench_drift.py [--minutes 10] [--long] [--walk 25] [--calibration-seconds 240]``.

The synthetic subject with random-walk electrode drift (``--walk`` uV/sqrt(s) per electrode), two
60 s calibration recordings of Experiment I, then one long test recording; everything is scored
against the raw tracker (what a user experiences), per minute and over the whole test.  Printed:

1. per-minute RMSE, the whole test's and the worst minute's against the first two minutes', for
   eq. (2) as the paper writes it (``cumulative``) and with the forgetting factor at several time
   constants (the default's choice);
2. the same test with a drift check every 30 s (a known point fixated for about 1 s), decoded
   without and with the anchors (the drift state with its hold gain, the default, and with a bias
   state only; ``--test-seeds`` repeats it on several test recordings); and what the checks can see: the decoder's error over each check's
   anchor samples, its s.d. within a check, the error's slow part (30 s centred mean) at the checks,
   and the worst minute once that slow part is removed by an oracle that knows the tracker (the
   ceiling of any bias correction);
3. a model fitted on two 20 s calibrations: refused by ``fit``, or its RMSE against the 60 s model's;
4. the paper's 30 s tests (I, I*, II, and I two months later) with both mean removals: CC per axis.

``--long`` adds a 60-minute test.  Every figure is a ratio against a baseline of the same run
(the first two minutes, or the model without anchors), so it can be compared across machines.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from shared.anchors import AnchorNoise, anchor_samples, drift_check_anchors, plan_drift_checks  # noqa: E402
from shared.metrics import pearson_cc, rmse, window_rmse  # noqa: E402
from shared.pipeline import ModelRefused, PipelineConfig, PositionDecoder, fit_model  # noqa: E402
from shared.study import record_500hz  # noqa: E402
from shared.synthetic import SubjectConfig  # noqa: E402
from shared.synthetic.subject import ELECTRODE_WALK_UV_PER_SQRT_S  # noqa: E402

AXES = ("x", "y", "z")


def _subject(seed: int, experiment: str, walk: float, month: float = 0.0, checks=()) -> SubjectConfig:
    return SubjectConfig(seed=seed, experiment=experiment, subject="B", month=month, eeg_rate=500.0,
                         electrode_walk_uv_per_sqrt_s=walk, drift_checks=tuple(checks))


def _fmt(v) -> str:
    return " / ".join(f"{x:5.2f}" for x in v)


def session_figures(decoded: np.ndarray, truth: np.ndarray) -> dict:
    """Whole-test and per-minute RMSE (cm) against the raw tracker, and the ratios of issue 15."""
    minutes = window_rmse(truth, decoded, 60.0)
    per_min = np.array([[w["rmse_cm"][a] for a in AXES] for w in minutes])
    first2 = rmse(truth[:60_000], decoded[:60_000]) * 100
    whole = rmse(truth, decoded) * 100
    return {"first2": first2, "whole": whole, "per_min": per_min, "whole_ratio": whole / first2,
            "worst_ratio": per_min.max(axis=0) / first2, "cc": pearson_cc(truth, decoded)}


def centred_mean(err: np.ndarray, seconds: float, rate_hz: float = 500.0) -> np.ndarray:
    """The slow part of an error: its mean over ``seconds`` centred on each sample (shorter at the ends)."""
    half = int(round(seconds * rate_hz / 2))
    csum = np.vstack([np.zeros((1, err.shape[1])), np.cumsum(err, axis=0)])
    k = np.arange(err.shape[0])
    lo, hi = np.maximum(k - half, 0), np.minimum(k + half + 1, err.shape[0])
    return (csum[hi] - csum[lo]) / (hi - lo)[:, None]


def anchor_diagnosis(decoded: np.ndarray, truth: np.ndarray, anchors: np.ndarray, first2: np.ndarray) -> dict:
    """What the anchors can see of the decoder's error (the README's "Left open").

    Per drift check: the mean decoded-minus-tracker error over its anchor samples, and its s.d.
    within the check; the error's slow part (its 30 s centred mean) at the same samples; and, as
    the ceiling of any bias correction, the worst minute once that slow part is removed (an oracle:
    it uses the tracker), against the first two minutes of the run without anchors.
    """
    err = decoded - truth
    slow = centred_mean(err, 30.0)
    has = np.isfinite(anchors[:, 0])
    starts = np.flatnonzero(has & ~np.concatenate([[False], has[:-1]]))
    stops = np.flatnonzero(has & ~np.concatenate([has[1:], [False]])) + 1
    means = np.array([err[a:b].mean(axis=0) for a, b in zip(starts, stops)])
    spread = np.array([err[a:b].std(axis=0) for a, b in zip(starts, stops)])
    slow_at = np.array([slow[a:b].mean(axis=0) for a, b in zip(starts, stops)])
    oracle = window_rmse(truth, decoded - slow, 60.0)
    worst = np.array([[w["rmse_cm"][a] for a in AXES] for w in oracle]).max(axis=0)
    return {"check_error_rms": np.sqrt(np.mean(means**2, axis=0)) * 100, "within_check_sd": spread.mean(axis=0) * 100,
            "slow_part_rms": np.sqrt(np.mean(slow_at**2, axis=0)) * 100,
            "check_minus_slow_rms": np.sqrt(np.mean((means - slow_at) ** 2, axis=0)) * 100,
            "oracle_worst_ratio": worst / first2}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="length of the long test (default 10)")
    ap.add_argument("--long", action="store_true", help="also a 60-minute test")
    ap.add_argument("--walk", type=float, default=ELECTRODE_WALK_UV_PER_SQRT_S,
                    help=f"electrode random walk, uV/sqrt(s) (default {ELECTRODE_WALK_UV_PER_SQRT_S:g}, the subject's; "
                         "issue 15 used 25)")
    ap.add_argument("--taus", default="5,15,30,60", help="time constants of the exponential mean to compare")
    ap.add_argument("--check-every", type=float, default=30.0, help="drift check period, seconds (default 30)")
    ap.add_argument("--calibration-seconds", type=float, default=60.0,
                    help="length of each of the two calibration recordings (default 60, the paper's); with "
                         "--walk 25 the acceptance rule wants 240")
    ap.add_argument("--quick", action="store_true", help="skip parts 3 and 4")
    ap.add_argument("--test-seeds", default="13",
                    help="seeds of the long tests with drift checks (default 13); with several, a table per seed "
                         "of the checks with the hold gain (the default) and with a bias state only")
    ap.add_argument("--default-tau", type=float, default=PipelineConfig().mean_time_constant_s,
                    help="the exponential mean's time constant to use as 'the default' in parts 2-4")
    args = ap.parse_args()
    t_start = time.perf_counter()
    walk = args.walk
    cal = [record_500hz(_subject(s, "I", walk), args.calibration_seconds) for s in (11, 12)]
    labels = cal[0].eeg_labels
    train = [(r.eeg, r.positions) for r in cal]
    configs = {"cumulative": PipelineConfig(mean_removal="cumulative")}
    for tau in (float(t) for t in args.taus.split(",")):
        configs[f"exponential {tau:g} s"] = PipelineConfig(mean_removal="exponential", mean_time_constant_s=tau)
    models = {}
    for name, cfg in configs.items():
        try:
            models[name] = fit_model(train, labels, cfg)
        except ModelRefused as exc:
            print(f"{name}: {exc}; its figures below are of the model forced past the rule")
            models[name + " (forced)"] = fit_model(train, labels, cfg, acceptance=None)
    default_name = f"exponential {args.default_tau:g} s"
    if default_name not in models:
        default_name += " (forced)"
    default_cfg = PipelineConfig(mean_time_constant_s=args.default_tau)
    print(f"walk {walk:g} uV/sqrt(s); calibration: two {args.calibration_seconds:g} s recordings of Experiment I; "
          "scored against the raw tracker")

    lengths = [args.minutes] + ([60.0] if args.long else [])
    for minutes in lengths:
        seconds = minutes * 60.0
        test = record_500hz(_subject(13, "I", walk), seconds)
        print(f"\n== {minutes:g}-minute test, no anchors: RMSE (cm) x / y / z")
        print(f"{'mean removal':<20}{'first 2 min':>22}{'whole':>22}{'whole / first 2':>22}{'worst min / first 2':>22}")
        for name, model in models.items():
            f = session_figures(PositionDecoder(model).process(test.eeg), test.positions)
            print(f"{name:<20}{_fmt(f['first2']):>22}{_fmt(f['whole']):>22}{_fmt(f['whole_ratio']):>22}{_fmt(f['worst_ratio']):>22}")
            if name in ("cumulative", "cumulative (forced)", default_name):
                print("   per minute: " + "; ".join(_fmt(r) for r in f["per_min"]))
        base = session_figures(PositionDecoder(models[default_name]).process(test.eeg), test.positions)

        checks = plan_drift_checks(seconds, args.check_every, seed=13)
        test_dc = record_500hz(_subject(13, "I", walk, checks=checks), seconds)
        A, SD = anchor_samples(drift_check_anchors(checks), test_dc.eeg.shape[0])
        print(f"\n== {minutes:g}-minute test with a drift check every {args.check_every:g} s "
              f"({len(checks)} checks, {int(np.isfinite(A[:, 0]).sum())} anchor samples), default model")
        for name in ("cumulative", "cumulative (forced)", default_name):
            if name not in models:
                continue
            model = models[name]
            off = session_figures(PositionDecoder(model).process(test_dc.eeg), test_dc.positions)
            print(f"{name}:")
            print(f"   without anchors: whole {_fmt(off['whole'])}, worst minute {_fmt(off['per_min'].max(axis=0))}")
            for label, noise in (("", AnchorNoise()), (" (bias state only)", AnchorNoise(gain_sd=0.0))):
                dec = PositionDecoder(model, anchor_noise=noise)
                on_path = dec.process(test_dc.eeg, anchors=A, anchor_sd=SD)
                on = session_figures(on_path, test_dc.positions)
                jump = np.abs(np.diff(on_path - PositionDecoder(model).process(test_dc.eeg), axis=0)).max() * 1000
                print(f"   with anchors{label}: whole {_fmt(on['whole'])}, worst minute {_fmt(on['per_min'].max(axis=0))}")
                print(f"   with / without anchors, whole: {_fmt(on['whole'] / off['whole'])}")
                print(f"   worst minute with anchors / first 2 min of the run without anchors: "
                      f"{_fmt(on['per_min'].max(axis=0) / base['first2'])}")
                print(f"   largest per-sample change of the drift correction: {jump:.3f} mm; hold gain "
                      f"{_fmt(dec.output.drift.g)}")
                print("   per minute with anchors: " + "; ".join(_fmt(r) for r in on["per_min"]))
            diag = anchor_diagnosis(PositionDecoder(model).process(test_dc.eeg), test_dc.positions, A, base["first2"])
            print(f"   what a check sees (cm): error over its anchor samples RMS {_fmt(diag['check_error_rms'])}, "
                  f"s.d. within a check {_fmt(diag['within_check_sd'])}; the error's 30 s mean there "
                  f"{_fmt(diag['slow_part_rms'])}, the check's error less that {_fmt(diag['check_minus_slow_rms'])}")
            print(f"   worst minute with the error's 30 s mean removed (oracle) / first 2 min: {_fmt(diag['oracle_worst_ratio'])}")

        seeds = [int(v) for v in args.test_seeds.split(",") if v.strip()]
        if len(seeds) > 1:
            print(f"\n== {minutes:g}-minute tests with a drift check every {args.check_every:g} s, default model, "
                  f"per test seed: with / without anchors (whole), worst minute with / first 2 min without")
            print(f"{'seed':<6}{'hold gain: with/without':>26}{'worst/first 2':>22}{'bias only: with/without':>26}{'worst/first 2':>22}")
            rows = []
            for seed in seeds:
                rec = record_500hz(_subject(seed, "I", walk), seconds)
                plain = session_figures(PositionDecoder(models[default_name]).process(rec.eeg), rec.positions)
                checks = plan_drift_checks(seconds, args.check_every, seed=seed)
                rec = record_500hz(_subject(seed, "I", walk, checks=checks), seconds)
                A, SD = anchor_samples(drift_check_anchors(checks), rec.eeg.shape[0])
                off = session_figures(PositionDecoder(models[default_name]).process(rec.eeg), rec.positions)
                row = []
                for noise in (AnchorNoise(), AnchorNoise(gain_sd=0.0)):
                    on = session_figures(PositionDecoder(models[default_name], anchor_noise=noise).process(
                        rec.eeg, anchors=A, anchor_sd=SD), rec.positions)
                    row += [on["whole"] / off["whole"], on["per_min"].max(axis=0) / plain["first2"]]
                rows.append(row)
                print(f"{seed:<6}" + "".join(f"{_fmt(v):>26}" if i % 2 == 0 else f"{_fmt(v):>22}" for i, v in enumerate(row)))
            rows = np.array(rows)
            print(f"{'mean':<6}" + "".join(f"{_fmt(v):>26}" if i % 2 == 0 else f"{_fmt(v):>22}" for i, v in enumerate(rows.mean(axis=0))))
            print(f"{'worst':<6}" + "".join(f"{_fmt(v):>26}" if i % 2 == 0 else f"{_fmt(v):>22}" for i, v in enumerate(rows.max(axis=0))))

    if not args.quick:
        print("\n== a model fitted on two 20 s calibrations (default settings)")
        short = [(r.eeg[:10_000], r.positions[:10_000]) for r in cal]
        test = record_500hz(_subject(13, "I", walk), args.minutes * 60.0)
        ref = session_figures(PositionDecoder(models[default_name]).process(test.eeg), test.positions)
        try:
            m20 = fit_model(short, labels, default_cfg)
            f = session_figures(PositionDecoder(m20).process(test.eeg), test.positions)
            print(f"   accepted: RMSE {_fmt(f['whole'])} cm, {_fmt(f['whole'] / ref['whole'])}x the 60 s model's (target <= 2)")
        except ModelRefused as exc:
            print(f"   {exc}")
        m20 = fit_model(short, labels, default_cfg, acceptance=None)
        f = session_figures(PositionDecoder(m20).process(test.eeg), test.positions)
        print(f"   (forced: RMSE {_fmt(f['whole'])} cm, CC {_fmt(f['cc'])}, {_fmt(f['whole'] / ref['whole'])}x the 60 s model's)")

        print("\n== the paper's 30 s tests, CC x / y / z against the raw tracker (two 60 s calibrations each)")
        for exp, month in (("I", 0.0), ("I*", 0.0), ("II", 0.0), ("I", 2.0)):
            for w in sorted({walk, 0.0}, reverse=True):
                cal_e = [record_500hz(_subject(s, exp, w), 60.0) for s in (21, 22)]
                test_e = record_500hz(_subject(23, exp, w, month=month), 30.0)
                row = []
                for cfg in (PipelineConfig(mean_removal="cumulative"), default_cfg):
                    m = fit_model([(r.eeg, r.positions) for r in cal_e], labels, cfg, acceptance=None)
                    row.append(pearson_cc(test_e.positions, PositionDecoder(m).process(test_e.eeg)))
                print(f"   {exp:<3} month {month:g} walk {w:>4g}: cumulative {_fmt(row[0])}   default {_fmt(row[1])}   "
                      f"difference {_fmt(row[1] - row[0])}")
    print(f"\n({time.perf_counter() - t_start:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
