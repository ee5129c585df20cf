"""How well the paper's decoder does on the synthetic subject: the analogue of Tables I and II.

For each experiment (I, I*, II) and input (EEG; EMG for I and I*), and each trial: two 60 s training
recordings at month 0 (the paper's channel selection needs two), a 30 s test recording at month 0
and one at month 2 (the same subject, the cap and the EMG electrodes put on again).  Files are
written as a lab would have them (BDF + tracker CSV) and fitted/scored with the same functions as
``neurogaze fit`` and ``neurogaze evaluate --json``.  Prints mean +- s.d. over trials of CC and RMSE
per axis, like the paper's tables.

Each row comes three times: ``N4SID`` is the decoder as ``neurogaze fit`` builds it (B, D re-fitted
for open-loop decoding, the default); ``N4SID, B/D of eqs. 21-22`` is ``neurogaze fit --focus
prediction``, the paper's literal B and D; ``LS read-out``
is a static least-squares map (with intercept) from the same preprocessed signals the decoder's
channel selection keeps (CAR-referenced EEG channels, or all EMG envelopes) to the same low-passed
positions.  The read-out is a reference for what the synthetic signals carry, computed in the same
run on the same files; it is not part of the project's decoder.

    python benchmarks/synthetic_quality.py [--trials 5] [--experiments I,I*,II] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from services.cli.offline import evaluate_files, fit_files
from shared.io.edf import SignalRecording, write_signals
from shared.io.positions import write_positions
from shared.io.recording import align_positions, load_positions, load_signals
from shared.metrics import axis_metrics
from shared.pipeline import FeatureExtractor, filter_positions
from shared.synthetic import SubjectConfig, SyntheticSubject


def write_recording(folder: Path, name: str, config: SubjectConfig, seconds: float) -> dict[str, str]:
    rec = SyntheticSubject(config).record(seconds)
    out = {"eeg": str(folder / f"{name}_eeg.bdf"), "pos": str(folder / f"{name}.csv")}
    write_signals(out["eeg"], SignalRecording(rec.eeg, list(rec.eeg_labels), config.eeg_rate, status=rec.status))
    if rec.emg is not None:
        out["emg"] = str(folder / f"{name}_emg.bdf")
        write_signals(out["emg"], SignalRecording(rec.emg, list(rec.emg_labels), config.emg_rate))
    write_positions(out["pos"], rec.tracker_t, rec.tracker_xyz)
    return out


def _prepared(model, sig: str, pos: str) -> tuple[np.ndarray, np.ndarray]:
    """Referenced, selected signals and low-passed positions of one recording on the 500 Hz clock."""
    rec = load_signals(sig, model.config.inputs, needed=model.channels)
    Z = align_positions(load_positions(pos), rec, pos)
    W = FeatureExtractor(model).referenced(rec.signals)[:, list(model.selected)]
    return W, filter_positions(Z, model.config.position_filter)


def least_squares_readout(model, train: list[tuple[str, str]], test: tuple[str, str]) -> dict:
    """Fit W -> Z by least squares on the training files (after the model's warm-up); score ``test``."""
    warm = int(round(model.config.warmup_s * 500.0))
    parts = [_prepared(model, s, p) for s, p in train]
    A = np.vstack([W[warm:] for W, _ in parts])
    Y = np.vstack([Z[warm:] for _, Z in parts])
    coef = np.linalg.lstsq(np.column_stack([A, np.ones(len(A))]), Y, rcond=None)[0]
    W, Z = _prepared(model, *test)
    return axis_metrics(Z, np.column_stack([W, np.ones(len(W))]) @ coef)


def run(experiments: list[str], trials: int, subject: str, eeg_rate: float, train_s: float, test_s: float,
        month_later: float) -> dict:
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="synthetic_quality_") as tmp:
        folder = Path(tmp)
        for exp in experiments:
            for trial in range(trials):
                base = 1000 * (trial + 1)
                cfg = lambda seed, month: SubjectConfig(seed=seed, experiment=exp, month=month,  # noqa: E731
                                                        subject=subject, eeg_rate=eeg_rate)
                tag = f"{exp.replace('*', 's')}_{trial}"
                train = [write_recording(folder, f"{tag}_train{k}", cfg(base + k, 0.0), train_s) for k in (1, 2)]
                tests = {"month 0": write_recording(folder, f"{tag}_test0", cfg(base + 3, 0.0), test_s),
                         f"month {month_later:g}": write_recording(folder, f"{tag}_test2", cfg(base + 4, month_later), test_s)}
                for inputs in ("eeg", "emg") if "emg" in train[0] else ("eeg",):
                    pairs = [(t[inputs], t["pos"]) for t in train]
                    # The table shows what every model does: fit's acceptance rule (issue 15) would
                    # refuse some (the literal B/D ones mostly), so they are fitted with --force.
                    model = fit_files(pairs, inputs=inputs, force=True)
                    literal = fit_files(pairs, inputs=inputs, focus="prediction", force=True)
                    for when, test in tests.items():
                        for label, m in (("N4SID", model), ("N4SID, B/D of eqs. 21-22", literal)):
                            r = evaluate_files(m, test[inputs], test["pos"], reference="filtered")  # the table's reference
                            key = f"{inputs.upper()} | {label} | Experiment {exp} | {when}"
                            results.setdefault(key, []).append({"cc": r["cc"], "rmse_cm": r["rmse_cm"], "order": r["order"],
                                                                "channels": len(r["channels"]),
                                                                "pcs": int(m.pca.basis.shape[1])})
                        ls = least_squares_readout(model, pairs, (test[inputs], test["pos"]))
                        key = f"{inputs.upper()} | LS read-out | Experiment {exp} | {when}"
                        results.setdefault(key, []).append({"cc": ls["cc"], "rmse_cm": ls["rmse_cm"]})
                print(f"  {exp} trial {trial + 1}/{trials} done", file=sys.stderr, flush=True)
    return results


def table(results: dict) -> str:
    head = "| Input | Decoder | Data | Test | CC_x | CC_y | CC_z | RMSE_x (cm) | RMSE_y (cm) | RMSE_z (cm) | n, PCs |"
    lines = [head, "|" + "---|" * 11]
    for key in sorted(results, key=lambda k: (k.split(" | ")[1] != "N4SID", k)):
        rows = results[key]
        inputs, decoder, data, when = key.split(" | ")
        cells = []
        for metric in ("cc", "rmse_cm"):
            for ax in "xyz":
                v = np.array([r[metric][ax] for r in rows])
                cells.append(f"{v.mean():.2f} ± {v.std():.2f}" if metric == "cc" else f"{v.mean():.1f} ± {v.std():.1f}")
        extra = (f"{np.mean([r['order'] for r in rows]):.1f}, {np.mean([r['pcs'] for r in rows]):.1f}"
                 if "order" in rows[0] else "")
        lines.append(f"| {inputs} | {decoder} | {data} | {when} | " + " | ".join(cells) + f" | {extra} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--experiments", default="I,I*,II")
    p.add_argument("--subject", default="S1")
    p.add_argument("--eeg-rate", type=float, default=2048.0)
    p.add_argument("--train-seconds", type=float, default=60.0)
    p.add_argument("--test-seconds", type=float, default=30.0)
    p.add_argument("--month-later", type=float, default=2.0)
    p.add_argument("--json", metavar="FILE", help="also write every trial's figures here")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    res = run(a.experiments.split(","), a.trials, a.subject, a.eeg_rate, a.train_seconds, a.test_seconds, a.month_later)
    print(table(res))
    print(f"\n{a.trials} trials per row (mean ± s.d.), subject {a.subject}, EEG at {a.eeg_rate:g} Hz; "
          f"train 2 x {a.train_seconds:g} s at month 0, test {a.test_seconds:g} s; {time.perf_counter() - t0:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
