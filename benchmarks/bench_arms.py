"""Benchmark of every registered arm (issue 18): tracking, joint-limit margin, controller step.

For each arm of :mod:`shared.robot.arms` (the PA-10 first, as the reference):

1. Closed-loop tracking in the MuJoCo simulator at 500 Hz, as ``bench_robot.py`` and
   ``neurogaze robot track`` run it: the 20 cm reach (one full cycle, 4 s) and the 20 x 10 cm
   figure-eight (ramp plus a loop, 5 s), both scaled by the arm's reach over the PA-10's, with and
   without the velocity feed-forward.  RMSE and largest error (mm); target under 1 mm with it (the
   PA-10's is about 0.06 mm).  Also the largest distance between MuJoCo's and Pinocchio's
   end-effector over the runs.
2. The smallest joint-limit margin (rad) over those runs.
3. One ``ArmController.step`` (median and p99, us), replaying the states and targets of the arm's
   own closed-loop figure-eight.  The arms are timed in alternating blocks of 500 steps, so machine
   noise (other work on this 2-core machine) hits them alike, and each is also given as a ratio to
   the PA-10's in the same run.  Targets: PA-10 median under 10 us; the 7-joint arms' under 15 us,
   i.e. at most 1.5 times the PA-10's (the ratio is the figure that survives a loaded machine).

4. A whole live session on the arm: ``neurogaze up --arm NAME`` (router, the five services, the
   recorder and the catalog owner as processes over Zenoh; the synthetic subject B, seed 1, so each
   arm's session decodes the same recording), with ``--calibration-seconds`` (60 by default: two
   30 s recordings) and ``--test-seconds`` (30); ``--force``: the model is used without fit's
   acceptance rule (which refuses one model in four of two 30 s recordings), so no run aborts.
   Its CC and RMSE per axis (eqs. 26-27, as ``up --json`` reports them: the decoder does not depend
   on the arm, so these agree across arms up to the live chain's timing), and from the session's
   MCAP file how closely the arm followed the decoded trajectory: the RMS distance (mm) between
   its end effector and the newest target (the decoded position after the workspace map) at each
   simulator step of the test phase after its first 3 s (the arm waits at home until the first
   decoded position, which comes just before the test phase: its way from there is not following),
   all on the controller's and simulator's send times; and the fraction of the phase's commands
   that tracked a target (the rest are the watchdog holding the arm while no fresh position came).
   Then why it follows as it does: how fast those targets move, and the same targets replayed
   offline (held on the 2 ms grid) through a fresh controller and the MuJoCo simulator, with the
   arm's limits and with ten times its acceleration limits, each with the share of steps whose
   command the acceleration limit cut.  The replay with the arm's limits reproduces the live figure
   without any live chain; the one with higher accelerations shows what the limit costs.
5. One frame per arm (``--frames-dir``, default ``docs/arms``: ``<name>.png``): the arm rendered by
   MuJoCo at its last recorded joint state of that session, with the decoded targets of the last
   5 s (orange) and the end effector's path (green) drawn in.

Run: ``MUJOCO_GL=egl .venv/bin/python benchmarks/bench_arms.py [--json] [--no-sessions]`` (needs the
``arms`` extra).  One session at a time (about 2 minutes each on this machine).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from shared.robot.arms import ARM_NAMES, get_arm
from shared.robot.tracking import run_closed_loop

# As in tests/shared/test_robot_tracking.py: one reach cycle; the figure-eight's ramp plus a loop.
DURATION = {"reach": 4.0, "figure8": 5.0}
PA10_STEP_TARGET_US = 10.0
SEVEN_JOINT_STEP_TARGET_US = 15.0
RMSE_TARGET_MM = 1.0


def bench_tracking(name: str) -> dict[str, object]:
    arm = get_arm(name)
    kin = arm.kinematics()
    figures: dict[str, object] = {}
    margin = np.inf
    fk = 0.0
    for path, seconds in DURATION.items():
        for ff in (True, False):
            run = run_closed_loop(path, seconds, feedforward=ff, arm=name)
            key = f"{path}_{'ff' if ff else 'eq25_alone'}"
            figures[key] = {"rmse_mm": run.rmse_mm, "max_error_mm": run.max_error_mm}
            margin = min(margin, run.min_joint_margin())
            fk = max(fk, run.fk_disagreement(kin))
    figures["min_joint_margin_rad"] = float(margin)
    figures["fk_mujoco_pinocchio_m"] = fk
    return figures


def bench_steps(n: int, names: list[str]) -> dict[str, dict[str, float]]:
    """Controller step times of the arms ``names`` (the PA-10 among them), interleaved in blocks of 500 steps."""
    replays = {}
    for name in names:
        run = run_closed_loop("figure8", n * 0.002, arm=name)
        replays[name] = (get_arm(name).controller(), run.desired, run.q, run.qdot, run.times)
    times = {name: np.empty(n, dtype=np.int64) for name in names}
    perf = time.perf_counter_ns
    block = 500
    for start in range(0, n, block):
        stop = min(n, start + block)
        for name in names:
            ctrl, targets, qs, qdots, ts = replays[name]
            out = times[name]
            step = ctrl.step
            for k in range(start, stop):
                t0 = perf()
                step(targets[k], qs[k], qdots[k], ts[k])
                out[k] = perf() - t0
    warm = n // 10
    result = {}
    for name in names:
        us = times[name][warm:] / 1000.0
        result[name] = {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99))}
    ref = result["pa10"]
    for name in names:
        result[name]["median_ratio_to_pa10"] = result[name]["median_us"] / ref["median_us"]
        result[name]["p99_ratio_to_pa10"] = result[name]["p99_us"] / ref["p99_us"]
    return result


ROOT = Path(__file__).resolve().parents[1]
NEUROGAZE = str(Path(sys.executable).with_name("neurogaze"))
# Seconds of decoded targets drawn into each arm's frame.
FRAME_TRAIL_S = 5.0
# Seconds at the start of the test phase left out of the following error (the arm's way from home).
FOLLOW_SETTLE_S = 3.0


def bench_session(name: str, calibration_s: float, test_s: float, workdir: Path, frames_dir: Path | None) -> dict:
    """``neurogaze up --arm name`` and what its report and MCAP file say (see the module notes)."""
    lake = workdir / name / "lake"
    cmd = [NEUROGAZE, "up", "--arm", name, "--calibration-seconds", f"{calibration_s:g}", "--test-seconds",
           f"{test_s:g}", "--force", "--json", "--timeout", "120", "--lake", str(lake),
           "--keep-logs", str(workdir / name / "logs")]
    started = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=calibration_s + test_s + 600, cwd=ROOT)
    if r.returncode != 0:
        raise RuntimeError(f"neurogaze up --arm {name} failed ({r.returncode}): {r.stderr[-2000:]}")
    out = json.loads(r.stdout.strip().splitlines()[-1])
    if out["arm"] != name:
        raise RuntimeError(f"neurogaze up --arm {name} ran arm {out['arm']!r}")
    rec = out.get("recording") or {}
    if rec.get("indexed"):
        path = lake / rec["path"]
    else:  # not (yet) indexed: the recorder's file itself, by its session id
        found = sorted(lake.rglob(f"{out['session']['session_id']}*.mcap"))
        if not found:
            raise RuntimeError(f"neurogaze up --arm {name}: no recording of the session under {lake} "
                               f"({rec.get('note', 'not indexed')}); logs in {workdir / name / 'logs'}")
        path = found[0]
    figures = file_figures(name, path, out["session"]["test"], frames_dir)
    figures.update({
        "commands_received": out["streams"]["robot/command"]["received"],
        "latency_p50_ms": out["latency_ms"]["p50"], "session_s": round(time.monotonic() - started, 1),
        "indexed": bool(rec.get("indexed")),
    })
    return figures


def _tracking_fraction(path: Path, t_first: int, t_last: int) -> float:
    from storage.mcap_reader import iter_messages

    stops = [m.message.stop for m in iter_messages(path, ["/robot/command"]) if t_first <= m.publish_time_ns <= t_last]
    return float(1.0 - np.mean(stops)) if stops else 0.0


def replay_figures(name: str, tt: np.ndarray, T: np.ndarray) -> dict:
    """Why the arm follows as it does: the session's targets replayed offline (module notes, 4).

    The targets the controller received in the test phase (``tt`` send times in ns, ``T`` positions),
    held on the 2 ms control grid, through a fresh controller and the MuJoCo simulator of the arm:
    with the arm's limits, and with its acceleration limits ten times higher; the first 3 s (the way
    from home) are left out as in the live figure.  Also how fast the targets move (on the 2 ms grid
    and over 20 ms) and the share of steps whose command change the acceleration limit cut.
    """
    from shared.robot.controller import ControllerConfig
    from shared.robot.model import JointLimits

    arm = get_arm(name)
    period = 0.002
    grid = np.arange(tt[0], tt[-1], period * 1e9)
    held = T[np.searchsorted(tt, grid, side="right") - 1]
    settle = int(FOLLOW_SETTLE_S / period)
    speed = np.linalg.norm(np.diff(held, axis=0), axis=1) / period
    speed20 = np.linalg.norm(held[10:] - held[:-10], axis=1) / (10 * period)
    figures: dict[str, object] = {
        "target_speed_m_s": {"rms": float(np.sqrt(np.mean(speed**2))), "p95": float(np.percentile(speed, 95)),
                             "rms_over_20ms": float(np.sqrt(np.mean(speed20**2))),
                             "p95_over_20ms": float(np.percentile(speed20, 95))},
    }
    lim = arm.limits
    fast = JointLimits(lim.lower, lim.upper, lim.velocity, lim.acceleration * 10.0)
    for key, limits in (("replay", lim), ("replay_acceleration_x10", fast)):
        run = run_closed_loop("replay", len(held) * period, arm=name, controller=arm.controller(ControllerConfig(limits=limits)),
                              target_fn=lambda t: held[min(int(round(t / period)), len(held) - 1)])
        err = run.errors[settle:]
        change = np.abs(np.diff(run.commands, axis=0))[settle - 1:]
        figures[key] = {"follow_rmse_mm": float(np.sqrt(np.mean(err**2)) * 1000.0),
                        "acceleration_limited_share": float(np.mean(np.any(change >= 0.999 * limits.acceleration * period, axis=1)))}
    return figures


def file_figures(name: str, path: Path, test: dict, frames_dir: Path | None) -> dict:
    """The session's CC and RMSE (``test``: its report's test phase), how closely the arm followed,
    and its frame, from its MCAP file ``path``."""
    from storage.mcap_reader import iter_messages

    first, end = test["first_index"], test["end_index"]
    # On one clock: each message's send time (the controller's and the simulator's, one host).  A
    # target's acquisition time is its EEG sample's, which under load can be seconds before the
    # controller got it (such positions are dropped as stale and never commanded).
    targets = [(m.publish_time_ns, (m.message.x_m, m.message.y_m, m.message.z_m))
               for m in iter_messages(path, ["/robot/target"]) if first <= m.message.header.sample_index < end]
    if not targets:
        raise RuntimeError(f"{path}: no robot targets in the test phase")
    t_first, t_last = targets[0][0], targets[-1][0]
    ee = [(m.publish_time_ns, (m.message.x_m, m.message.y_m, m.message.z_m))
          for m in iter_messages(path, ["/robot/ee_state"]) if t_first <= m.publish_time_ns <= t_last]
    joints = [(m.publish_time_ns, list(m.message.position_rad))
              for m in iter_messages(path, ["/robot/joint_state"]) if t_first <= m.publish_time_ns <= t_last]
    tt = np.array([t for t, _ in targets])
    T = np.array([p for _, p in targets])
    te = np.array([t for t, _ in ee])
    P = np.array([p for _, p in ee])
    newest = np.searchsorted(tt, te, side="right") - 1  # the newest target at each simulator step
    # The arm waits at home until the first decoded position, which comes just before the test phase
    # starts: the first seconds are its reach to the decoded trajectory, not the following of it.
    keep = (newest >= 0) & (te >= t_first + FOLLOW_SETTLE_S * 1e9)
    follow_mm = float(np.sqrt(np.mean(np.sum((P[keep] - T[newest[keep]]) ** 2, axis=1)))) * 1000.0
    figures = {
        "cc": test["cc"], "rmse_cm": test["rmse_cm"],
        "robot_follow_rmse_mm": follow_mm, "targets": int(tt.size), "ee_states": int(te.size),
        # Commands of the test phase that tracked a target (the rest: the watchdog holding the arm
        # because no fresh position came; under load, positions arrive late and are dropped as stale).
        "tracking_command_fraction": _tracking_fraction(path, t_first, t_last),
        **replay_figures(name, tt[tt >= t_first], T[tt >= t_first]),
    }
    if frames_dir is not None:
        sim = get_arm(name).simulator()
        try:
            sim.reset(joints[-1][1])
            trail = tt >= tt[-1] - FRAME_TRAIL_S * 1e9
            frame = sim.render(paths=[(T[trail], (0.9, 0.45, 0.1, 1.0)),
                                      (P[te >= tt[-1] - FRAME_TRAIL_S * 1e9], (0.1, 0.65, 0.25, 1.0))])
        finally:
            sim.close()
        from shared.robot.simulator import save_png

        frames_dir.mkdir(parents=True, exist_ok=True)
        save_png(frames_dir / f"{name}.png", frame)
        frame_path = (frames_dir / f"{name}.png").resolve()
        figures["frame"] = str(frame_path.relative_to(ROOT) if frame_path.is_relative_to(ROOT) else frame_path)
    return figures


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10000, help="controller steps to time per arm")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--no-sessions", action="store_true", help="skip the live `neurogaze up --arm` sessions")
    parser.add_argument("--calibration-seconds", type=float, default=60.0, help="each session's calibration (default 60)")
    parser.add_argument("--test-seconds", type=float, default=30.0, help="each session's test phase (default 30)")
    parser.add_argument("--frames-dir", type=Path, default=ROOT / "docs" / "arms",
                        help="where each arm's frame goes as <name>.png (default docs/arms)")
    parser.add_argument("--arms", default=",".join(ARM_NAMES), help="comma-separated arms (default: all; the "
                        "PA-10's controller step is timed in any case, as the reference)")
    parser.add_argument("--out", type=Path, help="also write the figures as JSON here, after each arm's session")
    args = parser.parse_args()
    names = [a.strip() for a in args.arms.split(",") if a.strip()]
    unknown = [a for a in names if a not in ARM_NAMES]
    if unknown or not names:
        parser.error(f"--arms: expected names of {', '.join(ARM_NAMES)}, got {args.arms!r}")
    timed = ["pa10"] + [n for n in names if n != "pa10"]  # the PA-10 is always timed: the reference
    figures: dict[str, dict[str, object]] = {}
    for name in names:
        arm = get_arm(name)
        figures[name] = {
            "joints": arm.n_joints,
            "task_joints": arm.n_task,
            "reach_m": arm.reach,
            **bench_tracking(name),
        }
    for name, step in bench_steps(args.steps, timed).items():
        if name in figures:
            figures[name]["controller_step"] = step
    if args.out:
        args.out.write_text(json.dumps({"arms": figures}))
    if not args.no_sessions:
        # Kept when a session fails (its services' logs and lake), removed when every one ran.
        tmp = Path(tempfile.mkdtemp(prefix="bench_arms_"))
        for name in names:
            print(f"[bench_arms] neurogaze up --arm {name} (work folder {tmp / name})", file=sys.stderr, flush=True)
            figures[name]["session"] = bench_session(name, args.calibration_seconds, args.test_seconds, tmp,
                                                     args.frames_dir)
            if args.out:  # each session's figures as soon as they are measured
                args.out.write_text(json.dumps({"arms": figures}))
        shutil.rmtree(tmp, ignore_errors=True)

    checks = []
    for name, f in figures.items():
        for key in ("reach_ff", "figure8_ff"):
            checks.append(f[key]["rmse_mm"] < RMSE_TARGET_MM)  # type: ignore[index]
        checks.append(f["fk_mujoco_pinocchio_m"] < 1e-9)  # type: ignore[operator]
        step = f["controller_step"]
        assert isinstance(step, dict)
        if name == "pa10":
            checks.append(step["median_us"] < PA10_STEP_TARGET_US)
        elif f["joints"] == 7:
            checks.append(step["median_ratio_to_pa10"] <= SEVEN_JOINT_STEP_TARGET_US / PA10_STEP_TARGET_US)
    ok = all(checks)
    if args.json:
        print(json.dumps({"arms": figures, "all_targets_met": ok}))
        return 0 if ok else 1
    print("arms benchmark (issue 18): closed loop at 500 Hz in MuJoCo, paths scaled by reach / 1.0 m")
    print(f"{'arm':6s} {'d/n':>4s} {'reach':>6s} | {'reach RMSE mm':>15s} | {'figure-8 RMSE mm':>16s} | "
          f"{'margin':>6s} | {'step median us':>15s} | {'step p99 us':>13s} | {'FK diff m':>9s}")
    print(f"{'':6s} {'':>4s} {'m':>6s} | {'ff':>6s} {'alone':>8s} | {'ff':>6s} {'alone':>9s} | {'rad':>6s} | "
          f"{'(x PA-10)':>15s} | {'(x PA-10)':>13s} |")
    for name, f in figures.items():
        step = f["controller_step"]
        assert isinstance(step, dict)
        print(
            f"{name:6s} {f['task_joints']}/{f['joints']:<2d} {f['reach_m']:6.3f} | "
            f"{f['reach_ff']['rmse_mm']:6.3f} {f['reach_eq25_alone']['rmse_mm']:8.3f} | "  # type: ignore[index]
            f"{f['figure8_ff']['rmse_mm']:6.3f} {f['figure8_eq25_alone']['rmse_mm']:9.3f} | "  # type: ignore[index]
            f"{f['min_joint_margin_rad']:6.3f} | "
            f"{step['median_us']:6.2f} ({step['median_ratio_to_pa10']:4.2f}x) | "
            f"{step['p99_us']:6.1f} ({step['p99_ratio_to_pa10']:4.2f}x) | {f['fk_mujoco_pinocchio_m']:9.1e}"
        )
    print(f"  targets: RMSE with feed-forward < {RMSE_TARGET_MM:g} mm on every arm; PA-10 step median < "
          f"{PA10_STEP_TARGET_US:g} us; 7-joint arms' < {SEVEN_JOINT_STEP_TARGET_US:g} us "
          f"(<= {SEVEN_JOINT_STEP_TARGET_US / PA10_STEP_TARGET_US:g}x the PA-10's); FK agreement < 1e-9 m")
    if not args.no_sessions:
        print(f"whole sessions: neurogaze up --arm NAME --calibration-seconds {args.calibration_seconds:g} "
              f"--test-seconds {args.test_seconds:g} --force (subject B, seed 1)")
        print(f"{'arm':6s} | {'CC x/y/z':>20s} | {'RMSE cm x/y/z':>20s} | {'arm follows decoded, RMS mm':>27s} | "
              f"{'replayed: mm, accel-cut':>23s} | {'a x10: mm, cut':>14s} | {'target m/s rms, p95':>19s} | frame")
        for name, f in figures.items():
            sess = f.get("session")
            if not isinstance(sess, dict):
                continue
            cc, rm = sess["cc"], sess["rmse_cm"]
            print(f"{name:6s} | {cc['x']:6.3f} {cc['y']:6.3f} {cc['z']:6.3f} | {rm['x']:6.2f} {rm['y']:6.2f} {rm['z']:6.2f} | "
                  f"{sess['robot_follow_rmse_mm']:27.2f} | "
                  f"{sess['replay']['follow_rmse_mm']:14.1f} {sess['replay']['acceleration_limited_share']:8.2f} | "
                  f"{sess['replay_acceleration_x10']['follow_rmse_mm']:6.1f} {sess['replay_acceleration_x10']['acceleration_limited_share']:7.2f} | "
                  f"{sess['target_speed_m_s']['rms']:9.2f} {sess['target_speed_m_s']['p95']:9.2f} | {sess.get('frame', '')}")
    print("  all targets met" if ok else "  TARGET MISSED")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
