"""``neurogaze simulate-subject``: write a synthetic recording as a lab would have it.

Files written into ``--out DIR``:

* ``eeg.bdf`` -- the 32 scalp channels of the Biosemi 10-20 cap (raw, with electrode offsets of tens
  of mV, microvolts) plus Biosemi's ``Status`` channel (bit 20 "CMS in range", trigger codes in the
  low bits: 1 recording start, 2 movement onset, 3 stop (I*), 4 new intended place (III), 5 start of
  a drift check's dwell);
* ``emg.bdf`` -- the five upper-arm muscles (Experiments I and I* only; the arm rests in II and III);
* ``positions.csv`` -- the tracker, ``t,x,y,z`` at 240 Hz, seconds from the first EEG sample, metres in
  the shoulder frame (x depth, y to the subject's left, z up): the hand (I, I*) or the moved object
  (II).  Experiment III has no ground truth, so no ``positions.csv``: ``intended_target.csv`` (same
  format) holds where the subject wanted the robot to go, which no instrument measured;
* ``anchors.csv`` -- with ``--drift-check-every S`` only: the drift checks' anchors, ``t,x,y,z``
  (seconds from the first EEG sample, metres in the shoulder frame), one row per 500 Hz sample of
  each check's settled dwell (:func:`shared.anchors.drift_check_anchors`); every S seconds the
  subject moves to a known point and fixates it for 1 s, in every experiment;
* ``subject.json`` -- the parameters (among them the electrode random walk, the drift checks, each
  with its point and times, and the real background), the files, and the session's cap placement.

``--real-background`` puts real human EEG (spkit's 14-channel sample, looped and scaled to the synthetic
background's power) in place of the synthetic background on the 14 channels it covers
(:mod:`shared.synthetic.real_background`).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

__all__ = ["register"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate-subject",
        help="write a synthetic subject's EEG/EMG BDF files and tracker CSV",
        description=__doc__.split("\n\n", 1)[0],
    )
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write into (created if needed)")
    p.add_argument("--seed", type=int, default=0, help="recording realisation (default 0)")
    p.add_argument("--experiment", default="I", metavar="I|I*|II|III", help="the paper's experiment (default I)")
    p.add_argument("--seconds", type=float, default=60.0, help="duration (default 60)")
    p.add_argument("--month", type=float, default=0.0, help="session time in months; a new value re-applies the cap (default 0)")
    p.add_argument("--subject", default="S1", help="subject name: its anatomy (default S1)")
    p.add_argument("--eeg-rate", type=int, default=2048, metavar="HZ", help="EEG rate: 2048 (default), 4096, 8192, 16384 or 500")
    p.add_argument("--emg-rate", type=int, default=1000, metavar="HZ", help="EMG rate: 1000 (default) or 2048")
    p.add_argument("--line-hz", type=int, default=50, choices=(50, 60), help="mains frequency (default 50)")
    p.add_argument("--drift-check-every", type=float, default=None, metavar="S",
                   help="a drift check every S seconds (move to a known point, fixate it 1 s) and their anchors "
                        "in anchors.csv (default: none)")
    p.add_argument("--electrode-walk", type=float, default=None, metavar="UV_PER_SQRT_S",
                   help="the electrodes' random-walk drift in uV/sqrt(s); 0 turns it off "
                        "(default 25, about 1 mV over an hour)")
    p.add_argument("--real-background", action="store_true",
                   help="real human EEG (spkit's 14-channel sample, looped, scaled to the synthetic background's "
                        "power) instead of the synthetic background on the channels it covers")
    p.set_defaults(func=_cmd_simulate)


def _cmd_simulate(args: argparse.Namespace) -> int:
    from shared.anchors import drift_check_anchors, plan_drift_checks, write_anchors
    from services.cli import UserError
    from shared.io.edf import SignalFileError, SignalRecording, write_signals
    from shared.io.positions import write_positions
    from shared.synthetic import EEG_LABELS, SubjectConfig, SyntheticSubject
    from shared.synthetic.subject import ELECTRODE_WALK_UV_PER_SQRT_S

    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UserError(f"--seconds must be a positive number; got {args.seconds}")
    if args.seconds > 24 * 3600:
        raise UserError(f"--seconds {args.seconds:g} is more than a day; write several recordings instead")
    walk = ELECTRODE_WALK_UV_PER_SQRT_S if args.electrode_walk is None else args.electrode_walk
    if not (math.isfinite(walk) and walk >= 0):
        raise UserError(f"--electrode-walk must be a non-negative number of uV/sqrt(s) (0 turns it off); got {walk}")
    checks = []
    if args.drift_check_every is not None:
        every = args.drift_check_every
        if not (math.isfinite(every) and every > 0):
            raise UserError(f"--drift-check-every must be a positive number of seconds; got {every}")
        try:
            checks = plan_drift_checks(args.seconds, every, seed=args.seed)
        except ValueError as exc:
            raise UserError(f"--drift-check-every {every:g}: {exc}") from None
    try:
        config = SubjectConfig(seed=args.seed, experiment=args.experiment, month=args.month, subject=args.subject,
                               eeg_rate=float(args.eeg_rate), emg_rate=float(args.emg_rate), line_hz=float(args.line_hz),
                               electrode_walk_uv_per_sqrt_s=float(walk), drift_checks=tuple(checks),
                               real_background=bool(args.real_background))
    except ValueError as exc:
        raise UserError(str(exc)) from None
    real = None
    if config.real_background:
        from shared.synthetic.real_background import RealBackgroundUnavailable, load_sample

        try:
            sample = load_sample()
        except RealBackgroundUnavailable as exc:
            raise UserError(f"--real-background: {exc}") from None
        real = {"source": "spkit eeg_sample_14ch (PhyAAt dataset, Emotiv EPOC)", "sample_seconds": sample.seconds,
                "sample_rate_hz": sample.rate_hz, "channels": [c for c in sample.labels if c in EEG_LABELS]}
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {str(out)!r} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create {str(out)!r}: {exc.strerror}") from None
    subject = SyntheticSubject(config)
    rec = subject.record(args.seconds)
    files: dict[str, str] = {}
    try:
        write_signals(out / "eeg.bdf", SignalRecording(rec.eeg, list(rec.eeg_labels), config.eeg_rate, status=rec.status))
        files["eeg"] = "eeg.bdf"
        if rec.emg is not None:
            write_signals(out / "emg.bdf", SignalRecording(rec.emg, list(rec.emg_labels), config.emg_rate))
            files["emg"] = "emg.bdf"
        if rec.tracker_xyz is not None:
            write_positions(out / "positions.csv", rec.tracker_t, rec.tracker_xyz)
            files["positions"] = "positions.csv"
        else:
            write_positions(out / "intended_target.csv", rec.intended_t, rec.intended_xyz)
            files["intended_target"] = "intended_target.csv"
        if args.drift_check_every is not None:
            # the subject's clock is the EEG file's: seconds from its first sample
            write_anchors(out / "anchors.csv", drift_check_anchors(checks))
            files["anchors"] = "anchors.csv"
    except (OSError, SignalFileError) as exc:
        raise UserError(f"cannot write into {str(out)!r}: {exc}") from None
    session = subject.session
    meta = {
        "generator": "neurogaze synthetic subject",
        "subject": config.subject,
        "experiment": config.experiment,
        "seed": config.seed,
        "month": config.month,
        "seconds": args.seconds,
        "eeg_rate_hz": config.eeg_rate,
        "emg_rate_hz": config.emg_rate if rec.emg is not None else None,
        "tracker_rate_hz": config.tracker_rate,
        "line_hz": config.line_hz,
        "electrode_walk_uv_per_sqrt_s": config.electrode_walk_uv_per_sqrt_s,
        "drift_check_every_s": args.drift_check_every,
        "real_background": real,
        "drift_checks": [{"point": list(c.point), "move_from_s": c.move_from_s, "dwell_from_s": c.dwell_from_s,
                          "dwell_to_s": c.dwell_to_s, "anchor_from_s": c.anchor_from_s} for c in config.drift_checks],
        "ground_truth": subject.experiment.has_ground_truth,
        "files": files,
        "eeg_channels": list(rec.eeg_labels),
        "emg_channels": list(rec.emg_labels) if rec.emg is not None else [],
        "frame": "shoulder: origin right acromion, x forward (depth), y left, z up; metres",
        "session": {
            "cap_rotation_deg": {"pitch": float(session.cap_angles_deg[0]), "roll": float(session.cap_angles_deg[1]),
                                 "yaw": float(session.cap_angles_deg[2])},
            "corneo_retinal_factor": session.crp_factor,
        },
    }
    (out / "subject.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {', '.join(files.values())} and subject.json into {out} "
          f"({args.seconds:g} s, Experiment {config.experiment}, subject {config.subject}, month {config.month:g})")
    return 0
