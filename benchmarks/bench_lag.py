"""How late the decoded path is, and what it costs in accuracy (issue 16): the paper's targets against ours.

For each test kind, and each trial: two 60 s calibration recordings of Subject B, a model fitted on
them per condition, and a test recording decoded by each model, scored against the raw tracker (the
tracker as measured, on the 500 Hz clock: what a user feels) with Pearson's CC per axis and
:func:`shared.metrics.lag_ms` (the lag, searched over -300 to +600 ms, that maximises CC; positive:
the decoded path is late).  Every condition decodes the same recordings in the same run.

Test kinds (``--kinds``): ``reaching`` (Experiment I, 30 s), ``pick-and-place`` (Experiment II, 30 s),
``stops`` (Experiment I*, reaching with stops of up to 2 s, 30 s),
``month-2`` (Experiment I two months later, the cap put on again, no retraining), ``real-background``
(Experiment I with real human EEG as the background, :mod:`shared.synthetic.real_background`) and,
with ``--long``, ``10-minute`` (Experiment I, one 600 s test).

Conditions (``--conditions``): ``paper`` (``fit --targets causal --lead-ms 0``: the positions
low-passed causally, about 106 ms late), ``default`` (what ``neurogaze fit`` does today: the
zero-phase targets with ``--lead-ms auto``), ``zero-phase`` (``--lead-ms 0``: the zero-phase targets
unled, the default until stop 20), ``auto`` (``--lead-ms auto``, the default's own lead rule spelt
out) and ``eq2`` (the default with ``--mean-removal cumulative``:
what the forgetting mean of issue 15 costs on 30 s tests).  Prints, per kind and condition, the mean over trials of CC and of
the lag with the lag's standard error, the pooled lag (where the trials' mean correlation curve
peaks: one trial's lag is noisy, its curve flat near the top), the mean change of CC against
``paper`` per axis, and with ``--json`` every trial.

Target (issue 16): lag at most 30 ms on every axis, CC no lower than the paper's targets' (within
0.01).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python benchmarks/bench_lag.py [--trials 8] [--kinds reaching,pick-and-place]
        [--conditions paper,default,auto] [--long] [--json out.json]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import replace  # noqa: E402

import numpy as np  # noqa: E402

from shared.metrics import axis_metrics, lag_curve, peak_lag_ms  # noqa: E402
from shared.pipeline import PipelineConfig, PositionDecoder, fit_model  # noqa: E402
from shared.study import record_500hz  # noqa: E402
from shared.synthetic import SubjectConfig  # noqa: E402

KINDS = {
    # kind: (experiment, test month, real background, test seconds)
    "reaching": ("I", 0.0, False, 30.0),
    "pick-and-place": ("II", 0.0, False, 30.0),
    "stops": ("I*", 0.0, False, 30.0),
    "month-2": ("I", 2.0, False, 30.0),
    "real-background": ("I", 0.0, True, 30.0),
    "10-minute": ("I", 0.0, False, 600.0),
}
CONDITIONS = {
    "paper": dict(targets="causal", lead="fixed", lead_ms=0.0),
    "default": {},
    "zero-phase": dict(targets="zero-phase", lead="fixed", lead_ms=0.0),  # the default before stop 20
    "auto": dict(lead="auto"),
    "eq2": dict(mean_removal="cumulative"),  # issue 15's question: the default with eq. (2)'s mean
}
AXES = ("x", "y", "z")


def run(kinds: list[str], conditions: list[str], trials: int, progress=print) -> dict:
    results: dict[str, dict[str, list[dict]]] = {}
    for kind in kinds:
        exp, month, real, test_s = KINDS[kind]
        for trial in range(trials):
            base = 1000 * (trial + 1)

            def cfg(seed: int, at: float) -> SubjectConfig:
                return SubjectConfig(seed=seed, experiment=exp, month=at, subject="B", eeg_rate=500.0,
                                     real_background=real)

            calibration = [record_500hz(cfg(base + k, 0.0), 60.0) for k in (1, 2)]
            test = record_500hz(cfg(base + 3, month), test_s)
            for name in conditions:
                config = replace(PipelineConfig(), **CONDITIONS[name])
                t0 = time.perf_counter()
                model = fit_model([(r.eeg, r.positions) for r in calibration], calibration[0].eeg_labels, config,
                                  acceptance=None)
                fit_s = time.perf_counter() - t0
                decoded = PositionDecoder(model).process(test.eeg)
                cc = axis_metrics(test.positions, decoded)["cc"]
                lags, curve = lag_curve(test.positions, decoded)
                lag = [peak_lag_ms(lags, curve[:, i]) for i in range(3)]
                results.setdefault(kind, {}).setdefault(name, []).append(
                    {"trial": trial, "cc": [cc[a] for a in AXES], "lag_ms": lag, "lags": lags, "curve": curve,
                     "order": model.system.order, "fit_s": fit_s, "lead_ms": list(np.broadcast_to(model.config.lead_ms, 3))})
            progress(f"  {kind} trial {trial + 1}/{trials} done")
    return results


def pooled_lag_ms(rows: list[dict]) -> list[float]:
    """Per axis, the lag at which the trials' mean correlation curve peaks: one lag for the test
    kind, far less noisy than one trial's (a 30 s trial's curve is flat near its top)."""
    lags = rows[0]["lags"]
    mean = np.mean([r["curve"] for r in rows], axis=0)
    return [peak_lag_ms(lags, mean[:, i]) for i in range(3)]


def table(results: dict) -> str:
    lines = ["| test | targets | CC x / y / z (raw tracker) | lag x / y / z (ms): mean of trials | +- s.e. | "
             "pooled lag (ms) | CC change vs paper | fit (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for kind, by_condition in results.items():
        paper = by_condition.get("paper")
        for name, rows in by_condition.items():
            cc = np.mean([r["cc"] for r in rows], axis=0)
            per_trial = np.array([r["lag_ms"] for r in rows])
            lag = per_trial.mean(axis=0)
            se = per_trial.std(axis=0, ddof=1) / np.sqrt(len(rows)) if len(rows) > 1 else np.full(3, np.nan)
            pooled = pooled_lag_ms(rows)
            change = "" if paper is None or name == "paper" else " / ".join(
                f"{v:+.3f}" for v in cc - np.mean([r["cc"] for r in paper], axis=0))
            lines.append(f"| {kind} | {name} | {' / '.join(f'{v:.3f}' for v in cc)} | "
                         f"{' / '.join(f'{v:.0f}' for v in lag)} | {' / '.join(f'{v:.0f}' for v in se)} | "
                         f"{' / '.join(f'{v:.0f}' for v in pooled)} | {change} | {np.mean([r['fit_s'] for r in rows]):.1f} |")
    return "\n".join(lines)


def paired_cc(results: dict) -> str:
    """Per kind, each condition's CC minus the first condition's on the same trials: mean +- s.e."""
    lines = []
    for kind, by_condition in results.items():
        names = list(by_condition)
        base = np.array([r["cc"] for r in by_condition[names[0]]])
        for name in names[1:]:
            diff = np.array([r["cc"] for r in by_condition[name]]) - base
            se = diff.std(axis=0, ddof=1) / np.sqrt(len(diff)) if len(diff) > 1 else np.full(3, np.nan)
            lines.append(f"{kind}: CC of {name} - {names[0]}, paired over {len(diff)} trials: "
                         + " / ".join(f"{m:+.3f} +- {e:.3f}" for m, e in zip(diff.mean(axis=0), se)))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--trials", type=int, default=8)
    p.add_argument("--kinds", default="reaching,pick-and-place,month-2,real-background")
    p.add_argument("--conditions", default="paper,default")
    p.add_argument("--long", action="store_true", help="add the 10-minute test")
    p.add_argument("--json", metavar="FILE")
    args = p.parse_args(argv)
    kinds = [k for k in args.kinds.split(",") if k] + (["10-minute"] if args.long else [])
    conditions = [c for c in args.conditions.split(",") if c]
    unknown = [k for k in kinds if k not in KINDS] + [c for c in conditions if c not in CONDITIONS]
    if unknown:
        p.error(f"unknown kind or condition: {', '.join(unknown)}")
    results = run(kinds, conditions, args.trials, progress=lambda s: print(s, file=sys.stderr, flush=True))
    print(f"Subject B, two 60 s calibrations, {args.trials} trial(s) each; mean over trials; against the raw tracker")
    print(table(results))
    if len(conditions) > 1:
        print(paired_cc(results))
    if args.json:
        with open(args.json, "w") as f:  # the curves stay out: 451 x 3 numbers a trial
            json.dump({k: {c: [{key: v for key, v in r.items() if key not in ("curve", "lags")} for r in rows] for c, rows in by.items()}
                       for k, by in results.items()}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
