"""Real human EEG as background (issue 16, part 4): our decoder against a plain implementation of the paper.

Recordings: the synthetic subject with its own background, and with ``real_background=True`` (spkit's
14-channel EEG sample in place of the synthetic background on the channels it covers,
:mod:`shared.synthetic.real_background`).  Per trial, as in Experiment I of ``benchmarks/
synthetic_quality.py``: two 60 s calibrations (seeds 1000 t + 1, + 2) and one 30 s test (+ 3) at month 0,
written as BDF + tracker CSV at 2048 Hz and read back onto the 500 Hz clock by the project's readers,
so that every method sees the same arrays.

Methods, each fitted on the two calibrations and decoding the test:

* ``ours``: :func:`shared.pipeline.fit_model` (defaults but the lead: ``--lead-ms 0``, since the stages
  below have none) and :class:`shared.pipeline.PositionDecoder`;
* ``plain``: the paper's method written here with scipy, stage by stage (:class:`Stages`, every field
  at its plain value): Butterworth ``lfilter`` order 2 at 2 Hz on the EEG (started in steady state on the
  first sample, as ours, so that the electrodes' tens of millivolts of offset do not ring), cumulative
  mean removal (eq. 2 as written), common average reference (eq. 4), order 3 at 3 Hz on the tracker;
  Pearson channel selection with the signed test over the two calibrations (eq. 5, rho_ij > rho_bar in
  both, rho_bar the highest threshold leaving two channels per coordinate); PCA of the covariance
  matrix keeping > 95 % of the variance (eqs. 6-7); min-max scaling to [-1, 1] (eq. 8); N4SID
  (:func:`shared.sysid.n4sid` with ``weighting="moesp"``, i.e. the SVD of eq. 15 unweighted, identified
  against the low-passed positions, N4SID's own B and D of eqs. 21-22) with the order among 2..4 at the
  largest drop of the singular values; decoding by the Kalman filter's prediction (no position
  measurement exists at test time, so it is the model run open loop, ``scipy.signal.dlsim``);
* one stage swapped at a time, both ways: plain with one of our stages, and ours (the same stage
  functions with every field at our value, ``ours, re-built``, which must equal ``ours``: a warning
  says when it does not) with one plain stage; and ours with the other channel selection (|rho|, ours
  before issue 16, or the oriented signed test, ours since).

Scores: CC and RMSE per axis (x is depth) against the tracker as measured (``raw``) and low-passed
by the causal filter of Section II-B (``filtered``, the paper's comparison; since ours is fitted to
zero-phase targets it does not reproduce that filter's delay, which the raw reference does not
reward).

    python benchmarks/bench_real_background.py [--trials 5] [--experiments I,II] [--json out.json]
        [--selection absolute|oriented]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
from scipy import signal

from shared.dsp import ExponentialMeanRemoval
from shared.features import fit_pca, select_channels
from shared.io.recording import align_positions, load_positions, load_signals
from shared.metrics import axis_metrics
from shared.pipeline import PipelineConfig, PositionDecoder, filter_positions, fit_model
from shared.sysid import n4sid, simulation_input_matrices

sys.path.insert(0, str(Path(__file__).resolve().parent))
from synthetic_quality import write_recording  # noqa: E402  (the same files as the quality table)

from shared.synthetic import SubjectConfig  # noqa: E402

RATE = 500.0
AXES = ("x", "y", "z")


@dataclass(frozen=True)
class Stages:
    """Where our method and the plain one differ; every default is the plain value, ``OURS`` ours."""

    mean_removal: str = "cumulative"  # ours: "exponential" (eq. 2 with a 5 s forgetting factor)
    warmup_s: float = 0.0  # ours: 2.0 (left out of selection, PCA and identification)
    selection: str = "signed"  # ours: "oriented" (each coordinate turned to its best channel's sign, then
    # the signed test; "absolute", |rho_ij| against the threshold, was ours before issue 16)
    pca: str = "covariance"  # ours: "svd" (shared.features.fit_pca: SVD of the uncentred W)
    order: str = "gap"  # ours: "floor_gap" (shared.sysid.select_order's default rule)
    input_matrices: str = "prediction"  # ours: "simulation" (B, D re-fitted for open-loop decoding)
    targets: str = "causal"  # ours: "zero-phase" (the output fitted to the hand as it was; A, C still causal)
    weighting: str = "moesp"  # ours: "cva" (N4SID's W1; "moesp" is W1 = I, the SVD of eq. 15 as written)
    car: bool = True  # both (eq. 4)


PLAIN = Stages()
OURS = Stages(mean_removal="exponential", warmup_s=2.0, selection="oriented", pca="svd", order="floor_gap",
              input_matrices="simulation", targets="zero-phase", weighting="cva")



# ---- the plain method, stage by stage ------------------------------------------------------------------

def lowpass(X: np.ndarray, order: int, cutoff_hz: float) -> np.ndarray:
    """Eq. (1) with scipy's ``lfilter``, started in steady state on the first sample."""
    b, a = signal.butter(order, cutoff_hz, fs=RATE)
    zi = signal.lfilter_zi(b, a)[:, None] * X[:1]
    return signal.lfilter(b, a, X, axis=0, zi=zi)[0]


def referenced(X: np.ndarray, st: Stages) -> np.ndarray:
    """Eqs. (1)-(4): low-pass, mean removal, common average reference."""
    Xf = lowpass(X, 2, 2.0)
    if st.mean_removal == "cumulative":
        W = Xf - np.cumsum(Xf, axis=0) / np.arange(1, Xf.shape[0] + 1)[:, None]
    else:
        W = ExponentialMeanRemoval(Xf.shape[1], 5.0, RATE).process(Xf)
    return W - W.mean(axis=1, keepdims=True) if st.car else W


def positions(Z: np.ndarray) -> np.ndarray:
    """Section II-B: order 3 at 3 Hz on the tracker."""
    return lowpass(Z, 3, 3.0)


def zero_phase(Z: np.ndarray) -> np.ndarray:
    """The same low-pass forward and backward (ours' training targets since issue 16, part 1)."""
    return signal.sosfiltfilt(signal.butter(3, 3.0, fs=RATE, output="sos"), Z, axis=0)


def selected_channels(Ws: list[np.ndarray], Ys: list[np.ndarray], st: Stages) -> np.ndarray:
    """Eq. (5) over the calibrations: rho_ij > rho_bar in every one, two channels per coordinate at least."""
    if st.selection == "absolute":
        return np.asarray(select_channels(list(zip(Ws, Ys)), signed=False).indices, dtype=np.intp)
    rho = np.stack([np.corrcoef(W.T, Y.T)[: W.shape[1], W.shape[1]:] for W, Y in zip(Ws, Ys)])  # (R, K, 3)
    if st.selection == "oriented":  # each coordinate turned so that its best channel correlates positively
        best = np.argmax(np.abs(rho).min(axis=0), axis=0)
        rho = rho * np.where(rho[:, best, np.arange(rho.shape[2])].mean(axis=0) < 0, -1.0, 1.0)
    worst = rho.min(axis=0)  # rho_ij > rho_bar in both recordings <=> min over them > rho_bar
    rho_bar = np.sort(worst, axis=0)[-2].min()  # just below it, every coordinate keeps two channels
    return np.flatnonzero((worst >= rho_bar).any(axis=1))


def pca_basis(W: np.ndarray, st: Stages) -> np.ndarray:
    """Eqs. (6)-(7): the eigenvectors of the covariance explaining more than 95 % of the variance."""
    if st.pca == "svd":
        return fit_pca(W, 0.95).basis
    eig, vec = np.linalg.eigh(np.cov(W.T).reshape(W.shape[1], W.shape[1]))
    eig, vec = eig[::-1], vec[:, ::-1]
    m = int(np.searchsorted(np.cumsum(eig) / eig.sum(), 0.95, side="right") + 1)
    return vec[:, : min(m, eig.size)]


def fit(recordings: list[tuple[np.ndarray, np.ndarray]], st: Stages) -> dict:
    warm = int(round(st.warmup_s * RATE))
    Ws = [referenced(X, st)[warm:] for X, _ in recordings]
    Zf = [(positions(Z) if st.targets == "causal" else zero_phase(Z))[warm:] for _, Z in recordings]
    lo, hi = np.vstack(Zf).min(axis=0), np.vstack(Zf).max(axis=0)
    Ys = [2.0 * (Z - lo) / (hi - lo) - 1.0 for Z in Zf]  # eq. (8)
    # as fit_model: with the simulation focus, A and C are identified against the causal targets
    causal = st.targets == "causal" or st.input_matrices != "simulation"
    dynamics = Ys if causal else [2.0 * (positions(Z)[warm:] - lo) / (hi - lo) - 1.0 for _, Z in recordings]
    sel = selected_channels(Ws, Ys, st)
    V = pca_basis(np.vstack([W[:, sel] for W in Ws]), st)
    Us = [W[:, sel] @ V for W in Ws]
    ident = n4sid(np.vstack(Us), np.vstack(dynamics), block_rows=20, order_rule=st.order, min_order=2, max_order=4,
                  weighting=st.weighting)
    B, D = ident.B, ident.D
    if st.input_matrices == "simulation":
        B, D = simulation_input_matrices(ident.A, ident.C, Us, Ys)
    return {"stages": st, "selected": sel, "basis": V, "A": ident.A, "B": B, "C": ident.C, "D": D, "lo": lo, "hi": hi,
            "order": ident.order}


def decode(model: dict, X: np.ndarray) -> np.ndarray:
    U = referenced(X, model["stages"])[:, model["selected"]] @ model["basis"]
    _, Y, _ = signal.dlsim((model["A"], model["B"], model["C"], model["D"], 1.0 / RATE), U)
    return model["lo"] + (Y + 1.0) * (model["hi"] - model["lo"]) / 2.0


# ---- the benchmark ---------------------------------------------------------------------------------------

def load(files: dict[str, str]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    rec = load_signals(files["eeg"], "eeg")
    return rec.signals, align_positions(load_positions(files["pos"]), rec, files["pos"]), rec.labels


def scores(Z: np.ndarray, decoded: np.ndarray) -> dict:
    return {"raw": axis_metrics(Z, decoded), "filtered": axis_metrics(positions(Z), decoded)}


def run(trials: int, experiments: list[str], backgrounds: list[str], subject: str, ours: Stages = OURS) -> dict:
    """``{background: {experiment: {method: [scores per trial]}}}`` with each method's order and channels."""
    swapped = [f.name for f in fields(Stages) if getattr(PLAIN, f.name) != getattr(ours, f.name)]
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="bench_real_background_") as tmp:
        for bg in backgrounds:
            for exp in experiments:
                rows: dict[str, list] = {}
                for trial in range(trials):
                    base = 1000 * (trial + 1)
                    cfg = lambda seed: SubjectConfig(seed=seed, experiment=exp, subject=subject,  # noqa: E731
                                                     real_background=(bg == "real"))
                    tag = f"{bg}_{exp.replace('*', 's')}_{trial}"
                    files = [write_recording(Path(tmp), f"{tag}_{k}", cfg(base + k), 60.0 if k < 3 else 30.0)
                             for k in (1, 2, 3)]
                    (X1, Z1, labels), (X2, Z2, _), (Xt, Zt, _) = (load(f) for f in files)
                    train = [(X1, Z1), (X2, Z2)]
                    # Unled: the stages compared here have no lead (the automatic lead, the default since
                    # stop 20, moves the output's timing after every stage below), and 'ours, re-built'
                    # must equal this model.
                    model = fit_model(train, labels, PipelineConfig(lead="fixed", lead_ms=0.0), acceptance=None)
                    r = scores(Zt, PositionDecoder(model).process(Xt))
                    r.update(order=model.system.order, channels=model.selected_channels, pcs=model.pca.n_components)
                    rows.setdefault("ours", []).append(r)
                    variants = {"plain": PLAIN, "ours, re-built": ours}
                    for s in swapped:
                        variants[f"plain with our {s}"] = replace(PLAIN, **{s: getattr(ours, s)})
                        variants[f"ours with plain {s}"] = replace(ours, **{s: getattr(PLAIN, s)})
                    for sel in ("absolute", "oriented"):
                        if sel != ours.selection:
                            variants[f"ours with {sel} selection"] = replace(ours, selection=sel)
                    for name, st in variants.items():
                        m = fit(train, st)
                        r = scores(Zt, decode(m, Xt))
                        r.update(order=m["order"], channels=[labels[i] for i in m["selected"]], pcs=int(m["basis"].shape[1]))
                        rows.setdefault(name, []).append(r)
                    print(f"  {bg} background, Experiment {exp}, trial {trial + 1}/{trials} done", file=sys.stderr,
                          flush=True)
                out.setdefault(bg, {})[exp] = rows
    return out


def _cell(rows: list, ref: str, metric: str, ax: str) -> str:
    v = np.array([r[ref][metric][ax] for r in rows])
    return f"{v.mean():.3f} ± {v.std():.3f}" if metric == "cc" else f"{v.mean():.2f} ± {v.std():.2f}"


def table(results: dict, ref: str) -> str:
    lines = [f"Scored against the {ref} tracker (CC, RMSE in cm; mean ± s.d. over trials)", "",
             "| Background | Exp. | Method | CC_x (depth) | CC_y | CC_z | RMSE_x | RMSE_y | RMSE_z | order | channels | PCs |",
             "|" + "---|" * 12]
    for bg, by_exp in results.items():
        for exp, rows in by_exp.items():
            for name, rs in rows.items():
                cells = [_cell(rs, ref, "cc", a) for a in AXES] + [_cell(rs, ref, "rmse_cm", a) for a in AXES]
                extra = [f"{np.mean([r['order'] for r in rs]):.1f}", f"{np.mean([len(r['channels']) for r in rs]):.1f}",
                         f"{np.mean([r['pcs'] for r in rs]):.1f}"]
                lines.append(f"| {bg} | {exp} | {name} | " + " | ".join(cells + extra) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=5)
    p.add_argument("--experiments", default="I")
    p.add_argument("--backgrounds", default="real,synthetic")
    p.add_argument("--subject", default="S1")
    p.add_argument("--selection", default=OURS.selection, choices=("absolute", "oriented"),
                   help="the channel selection of the re-built ours: fit_model's (oriented since issue 16; absolute "
                        "before); 'ours, re-built' must then equal 'ours'")
    p.add_argument("--json", metavar="FILE", help="also write every trial's figures here")
    a = p.parse_args(argv)
    t0 = time.perf_counter()
    ours = replace(OURS, selection=a.selection)
    res = run(a.trials, a.experiments.split(","), a.backgrounds.split(","), a.subject, ours)
    for ref in ("filtered", "raw"):
        print(table(res, ref) + "\n")
    for bg, by_exp in res.items():
        for exp, rows in by_exp.items():
            # N4SID is sensitive to rounding (its Gram route or its fallback), so a few 1e-3 of CC may part
            # two equal methods; another channel, component count or order means another method.
            pairs = list(zip(rows["ours"], rows["ours, re-built"]))
            gap = max(abs(r["raw"]["cc"][ax] - q["raw"]["cc"][ax]) for r, q in pairs for ax in AXES)
            same = all(r["channels"] == q["channels"] and r["pcs"] == q["pcs"] and r["order"] == q["order"] for r, q in pairs)
            if not same or gap > 0.01:
                print(f"WARNING: {bg} background, Experiment {exp}: 'ours, re-built' is not fit_model's 'ours' (CC up to "
                      f"{gap:.4f} apart{'' if same else ', other channels, components or order'}; see --selection)")
    print(f"{a.trials} trials, subject {a.subject}; train 2 x 60 s, test 30 s at month 0; "
          f"{time.perf_counter() - t0:.0f} s")
    if a.json:
        Path(a.json).write_text(json.dumps({"stages": {"plain": asdict(PLAIN), "ours": asdict(ours)}, "results": res},
                                           indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
