"""Offline commands: ``neurogaze fit``, ``neurogaze evaluate`` and ``neurogaze decode``.

These are a contract other tools script against (issue 2):

* ``neurogaze fit --train EEG POS [--train EEG POS ...] --out MODEL [--order N] [--block-rows I] [--inputs eeg|emg]
  [--mean-removal exponential|cumulative] [--mean-time-constant S] [--force]``
* ``neurogaze evaluate --model MODEL --eeg EEG --positions POS [--anchors CSV] [--window S] [--reference raw|filtered] [--json]``
* ``neurogaze decode --model MODEL --eeg EEG [--anchors CSV] --out decoded.csv``

``fit`` refuses a model that would run away (issue 15; :class:`shared.pipeline.AcceptanceRule`): one
line saying why and "calibrate longer", exit status 1; ``--force`` writes it anyway.  Anchors
(:mod:`shared.anchors`) are known points the person looked at, fused by the decoder's drift state.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from services.cli import UserError

__all__ = ["register", "fit_files", "evaluate_files", "decode_file"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="fit the paper's decoder from training recordings (BDF/EDF + t,x,y,z CSV)")
    p.add_argument("--train", nargs=2, action="append", metavar=("EEG", "POS"), required=True,
                   help="a training recording: signal file and position CSV (give it twice or more for EEG)")
    p.add_argument("--out", required=True, metavar="MODEL", help="model file to write (JSON)")
    p.add_argument("--order", type=int, default=None, help="state dimension n (default: chosen from the singular values)")
    p.add_argument("--max-order", type=int, default=4, help="largest order the automatic choice may pick (default 4, the paper's range 2-4)")
    p.add_argument("--block-rows", type=int, default=20, metavar="I", help="N4SID block rows i (default 20)")
    p.add_argument("--inputs", choices=("eeg", "emg"), default="eeg", help="signal type of the files (default eeg)")
    p.add_argument("--focus", choices=("prediction", "simulation"), default="simulation",
                   help="B and D re-fitted for open-loop decoding (simulation, default) or N4SID's own (prediction: the paper's eqs. 21-22)")
    p.add_argument("--signed", action="store_true", help="channel selection on signed rho (the paper's literal test) instead of |rho|")
    p.add_argument("--mean-removal", choices=("exponential", "cumulative"), default="exponential",
                   help="eq. (2) with a forgetting factor that follows electrode drift (exponential, default) "
                        "or exactly as the paper writes it (cumulative)")
    p.add_argument("--mean-time-constant", type=float, default=5.0, metavar="S",
                   help="time constant of the exponential mean, seconds (default 5)")
    p.add_argument("--targets", choices=("causal", "zero-phase"), default=None,
                   help="positions the model is identified against: low-passed forward as the paper does (causal, "
                        "about 106 ms late) or forward and backward (zero-phase; the decoder stays causal)")
    p.add_argument("--lead-ms", default=None, metavar="MS|auto",
                   help="fit the output to targets led by MS milliseconds (-1000..1000; negative: delayed), or "
                        "'auto' (the default): per axis, by the lag the model shows on the held-out calibration recording; "
                        "0 with --targets causal is the paper's method")
    p.add_argument("--force", action="store_true",
                   help="write the model even if it fails the acceptance rule (held-out score, drift gain)")
    p.add_argument("--json", action="store_true", help="print a JSON summary of the fitted model")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("evaluate", help="decode a recording with a model and print CC and RMSE per axis (eqs. 26-27)")
    p.add_argument("--model", required=True)
    p.add_argument("--eeg", required=True, metavar="EEG", help="signal file (BDF/EDF; EMG file for an EMG model)")
    p.add_argument("--positions", required=True, metavar="POS", help="position CSV t,x,y,z")
    p.add_argument("--kalman", action="store_true", help="decode with the Kalman filter of the stochastic model (no measurements fused)")
    _anchor_arguments(p)
    p.add_argument("--window", type=float, default=60.0, metavar="S",
                   help="length of the windows of window_rmse_cm, seconds (default 60: per minute)")
    p.add_argument("--reference", choices=("raw", "filtered"), default="raw",
                   help="score against the tracker as measured (raw, default: what a user experiences) or low-passed "
                        "like the training targets (filtered: the paper's comparison)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("decode", help="decode a recording into positions (CSV t,x,y,z on the 500 Hz clock)")
    p.add_argument("--model", required=True)
    p.add_argument("--eeg", required=True, metavar="EEG")
    p.add_argument("--out", required=True, metavar="CSV")
    _anchor_arguments(p)
    p.set_defaults(func=_cmd_decode)


def _anchor_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--anchors", metavar="CSV",
                   help="known points the person looked at, t,x,y,z[,sd_m] (seconds, metres): fused as position "
                        "measurements of a drift state (see shared/anchors.py for the noise model)")
    p.add_argument("--anchor-sd", type=float, default=None, metavar="M",
                   help="default s.d. of an anchor, metres (default 0.02; a file's sd_m column overrides it per row)")
    p.add_argument("--anchor-walk", type=float, default=None, metavar="M_PER_SQRT_S",
                   help="random walk of the drift state, metres per sqrt(s) (default 0.003)")
    p.add_argument("--anchor-correlation", type=float, default=None, metavar="S",
                   help="how long the decoder's error stays correlated, seconds: the anchor samples of one such "
                        "interval count as one measurement (default: by the model's mean removal, 8 under the forgetting "
                        "mean, 1 under eq. 2's; smaller trusts each drift check more)")
    p.add_argument("--anchor-gain-sd", type=float, default=None, metavar="FRACTION",
                   help="prior s.d. of the hold gain, the share of a held point's distance from the workspace centre "
                        "the decoder falls short of (default 0.5; 0: no hold gain, a bias state only)")


def _anchor_noise(args: argparse.Namespace):
    from shared.anchors import AnchorNoise

    kw = {}
    if args.anchor_sd is not None:
        kw["sd_m"] = args.anchor_sd
    if args.anchor_walk is not None:
        kw["walk_m_per_sqrt_s"] = args.anchor_walk
    if args.anchor_correlation is not None:
        kw["correlation_s"] = args.anchor_correlation
    if args.anchor_gain_sd is not None:
        kw["gain_sd"] = args.anchor_gain_sd
    try:
        return AnchorNoise(**kw)
    except ValueError as exc:
        raise UserError(str(exc).replace("anchor noise sd_m", "--anchor-sd").replace("anchor noise walk_m_per_sqrt_s", "--anchor-walk")
                        .replace("anchor noise gain_sd", "--anchor-gain-sd")
                        .replace("anchor noise correlation_s", "--anchor-correlation")) from None


def _load_anchors(path: str | None):
    if path is None:
        return None
    from shared.anchors import AnchorFileError, read_anchors

    try:
        return read_anchors(path)
    except AnchorFileError as exc:
        raise UserError(str(exc)) from None


def _load_model(path: str):
    from shared.model_file import ModelFileError, load_model

    try:
        return load_model(path)
    except ModelFileError as exc:
        raise UserError(str(exc)) from None


def fit_files(pairs: list[tuple[str, str]], *, inputs: str = "eeg", order: int | None = None,
              block_rows: int = 20, signed: bool = False, max_order: int = 4, focus: str = "simulation",
              mean_removal: str = "exponential", mean_time_constant_s: float = 5.0, force: bool = False,
              targets: str | None = None, lead_ms: float | str | None = None):
    """Load, validate and fit; every problem (a refused model included) becomes a :class:`UserError`."""
    from shared.io.recording import RecordingError, align_positions, file_digest, load_positions, load_signals
    from shared.pipeline import AcceptanceRule, PipelineConfig, fit_model

    if block_rows < 1:
        raise UserError(f"--block-rows must be >= 1; got {block_rows}")
    if order is not None and order < 1:
        raise UserError(f"--order must be >= 1; got {order}")
    recordings, training, labels = [], [], None
    try:
        for sig_path, pos_path in pairs:
            rec = load_signals(sig_path, inputs, needed=labels)
            if labels is None:
                labels = rec.labels
            Z = align_positions(load_positions(pos_path), rec, pos_path)
            recordings.append((rec.signals, Z))
            training.append({
                "signals": str(Path(sig_path).resolve()), "positions": str(Path(pos_path).resolve()),
                "signals_sha256": file_digest(sig_path), "positions_sha256": file_digest(pos_path),
                "source_rate_hz": rec.source_rate, "samples_500hz": int(rec.signals.shape[0]),
            })
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    if max_order < 1:
        raise UserError(f"--max-order must be >= 1; got {max_order}")
    if not (np.isfinite(mean_time_constant_s) and mean_time_constant_s > 0):
        raise UserError(f"--mean-time-constant must be a positive number of seconds; got {mean_time_constant_s}")
    defaults = PipelineConfig()
    lead, lead_value = defaults.lead, defaults.lead_ms
    if lead_ms is not None:
        lead, lead_value = _lead_argument(lead_ms)
    config = PipelineConfig(inputs=inputs, order=order, block_rows=block_rows, signed_correlation=signed, max_order=max_order,
                            focus=focus, mean_removal=mean_removal, mean_time_constant_s=mean_time_constant_s,
                            targets=defaults.targets if targets is None else targets, lead=lead, lead_ms=lead_value)
    try:
        return fit_model(recordings, labels, config, provenance={"training": training},
                         acceptance=None if force else AcceptanceRule())
    except ValueError as exc:
        raise UserError(str(exc)) from None


def _decode(model, sig_path: str, *, kalman: bool = False, anchors=None, anchor_noise=None):
    from shared.anchors import anchor_samples
    from shared.io.recording import RecordingError, load_signals
    from shared.pipeline import PositionDecoder

    try:
        rec = load_signals(sig_path, model.config.inputs, needed=model.channels)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    decoder = PositionDecoder(model, kalman=kalman, anchor_noise=anchor_noise)
    if anchors is None:
        return rec, decoder.process(rec.signals)
    A, SD = anchor_samples(anchors, rec.signals.shape[0])
    return rec, decoder.process(rec.signals, anchors=A, anchor_sd=SD)


def evaluate_files(model, sig_path: str, pos_path: str, *, kalman: bool = False, anchors=None, anchor_noise=None,
                   window_s: float = 60.0, reference: str = "raw") -> dict:
    """Decode ``sig_path`` and score it against ``pos_path``: the tracker on the 500 Hz clock as
    measured (``reference="raw"``) or low-passed as in training (``"filtered"``)."""
    from shared.io.recording import RecordingError, align_positions, load_positions
    from shared.metrics import window_rmse
    from shared.pipeline import filter_delays_ms, reference_positions, score_positions

    if not (np.isfinite(window_s) and window_s > 0):
        raise UserError(f"--window must be a positive number of seconds; got {window_s}")
    rec, decoded = _decode(model, sig_path, kalman=kalman, anchors=anchors, anchor_noise=anchor_noise)
    try:
        Z = align_positions(load_positions(pos_path), rec, pos_path)
    except RecordingError as exc:
        raise UserError(str(exc)) from None
    if reference not in ("raw", "filtered"):
        raise UserError(f"--reference must be raw or filtered; got {reference!r}")
    result = score_positions(Z, decoded, model.config.position_filter, reference=reference)
    actual = reference_positions(Z, model.config.position_filter, reference)
    result["filter_delay_ms"] = filter_delays_ms(model.config)  # the filters' own share, apart from lag_ms
    result["window_s"] = float(window_s)
    result["window_rmse_cm"] = window_rmse(actual, decoded, window_s)
    result["anchors"] = 0 if anchors is None else len(anchors)
    result["order"] = model.system.order
    result["channels"] = model.selected_channels
    result["samples"] = int(decoded.shape[0])
    result["inputs"] = model.config.inputs
    return result


def decode_file(model, sig_path: str, *, anchors=None, anchor_noise=None) -> np.ndarray:
    return _decode(model, sig_path, anchors=anchors, anchor_noise=anchor_noise)[1]


def _lead_argument(value: float | str) -> tuple[str, float]:
    """``--lead-ms``: ("auto", 0.0) or ("fixed", MS)."""
    if isinstance(value, str) and value.strip().lower() == "auto":
        return "auto", 0.0
    try:
        ms = float(value)
    except (TypeError, ValueError):
        raise UserError(f"--lead-ms must be a number of milliseconds or 'auto'; got {value!r}") from None
    if not (np.isfinite(ms) and -1000.0 <= ms <= 1000.0):
        raise UserError(f"--lead-ms must lie in -1000..1000 or be 'auto'; got {value}")
    return "fixed", ms


def _cmd_fit(args: argparse.Namespace) -> int:
    from shared.model_file import save_model
    from shared.pipeline import filter_delays_ms, lead_axes_ms

    model = fit_files([tuple(p) for p in args.train], inputs=args.inputs, order=args.order,
                      block_rows=args.block_rows, signed=args.signed, max_order=args.max_order, focus=args.focus,
                      mean_removal=args.mean_removal, mean_time_constant_s=args.mean_time_constant, force=args.force,
                      targets=args.targets, lead_ms=args.lead_ms)
    try:
        save_model(model, args.out)
    except OSError as exc:
        raise UserError(f"cannot write model {args.out!r}: {exc.strerror or exc}") from None
    summary = {
        "model": args.out, "inputs": model.config.inputs, "order": model.system.order,
        "channels": model.selected_channels, "components": model.pca.n_components,
        "threshold": None if model.selection is None else model.selection.threshold,
        "fit_seconds": round(model.provenance["fit_seconds"], 4),
        "mean_removal": model.config.mean_removal, "mean_time_constant_s": model.config.mean_time_constant_s,
        "targets": model.config.targets, "lead": model.config.lead, "lead_ms": list(lead_axes_ms(model.config)),
        "filter_delay_ms": filter_delays_ms(model.config),
        "cross_validation": _cv_summary(model.provenance.get("cross_validation")),
    }
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"fitted {summary['inputs'].upper()} model of order {summary['order']} on "
              f"{len(summary['channels'])} channel(s) ({', '.join(summary['channels'])}), "
              f"{summary['components']} principal component(s); wrote {args.out}")
        cv = summary["cross_validation"]
        if cv:
            print(f"held-out calibration recording: CC {' / '.join(f'{v:.2f}' for v in cv['cc'])}, "
                  f"RMSE {' / '.join(f'{v:.1f}' for v in cv['rmse_cm'])} cm (x / y / z)"
                  + (f", lag {' / '.join(f'{v:.0f}' for v in cv['lag_ms'])} ms" if cv.get("lag_ms") else ""))
    return 0


def _cv_summary(cv: dict | None) -> dict | None:
    if not cv:
        return None
    out = {"cc": [round(v, 4) for v in cv["cc"]], "rmse_cm": [round(v * 100, 3) for v in cv["rmse_m"]]}
    if "lag_ms" in cv:  # models fitted since issue 16: the held-out lag against the hand
        out["lag_ms"] = [round(v, 1) for v in cv["lag_ms"]]
    return out


def _cmd_evaluate(args: argparse.Namespace) -> int:
    model = _load_model(args.model)
    result = evaluate_files(model, args.eeg, args.positions, kalman=args.kalman, anchors=_load_anchors(args.anchors),
                            anchor_noise=_anchor_noise(args), window_s=args.window, reference=args.reference)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"{'axis':<6}{'CC':>8}{'RMSE (cm)':>12}{'lag (ms)':>10}   against the {result['reference']} tracker")
    for ax in ("x", "y", "z"):
        lag = result["lag_ms"][ax]
        print(f"{ax:<6}{result['cc'][ax]:>8.3f}{result['rmse_cm'][ax]:>12.2f}{'n/a' if lag is None else f'{lag:.0f}':>10}")
    print(f"order {result['order']}, channels {', '.join(result['channels'])}")
    windows = result["window_rmse_cm"]
    if len(windows) > 1:
        print(f"RMSE (cm) per {args.window:g} s window, x / y / z:")
        for w in windows:
            r = w["rmse_cm"]
            print(f"  {w['start_s']:>7.0f}-{w['end_s']:<7.0f} {r['x']:6.2f} {r['y']:6.2f} {r['z']:6.2f}")
    return 0


def _cmd_decode(args: argparse.Namespace) -> int:
    from shared.io.positions import write_positions
    from shared.dsp import EEG_RATE

    model = _load_model(args.model)
    decoded = decode_file(model, args.eeg, anchors=_load_anchors(args.anchors), anchor_noise=_anchor_noise(args))
    t = np.arange(decoded.shape[0]) / EEG_RATE
    try:
        write_positions(args.out, t, decoded)
    except OSError as exc:
        raise UserError(f"cannot write {args.out!r}: {exc.strerror or exc}") from None
    print(f"decoded {decoded.shape[0]} samples ({decoded.shape[0] / EEG_RATE:.1f} s) to {args.out}", file=sys.stderr)
    return 0
