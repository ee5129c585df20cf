"""``neurogaze robot``: the arms, their simulator and the eq. (25) controller from the command line.

``neurogaze robot arms [--json]`` lists the registered arms (:mod:`shared.robot.arms`): joints used
by eq. (25), reach and where the description comes from.

``neurogaze robot track --path reach|figure8 --seconds S [--arm NAME] [--render out.png]
[--video out.gif] --json`` runs the closed loop (controller + MuJoCo simulator, 500 Hz) on a
reference path on the arm (``pa10`` by default) and prints the tracking RMSE and maximum error (mm),
the smallest margin to any joint limit (rad), the controller's step time (us, median and 99th
percentile) and ``fk_mujoco_pinocchio_m``, the largest distance between MuJoCo's and Pinocchio's
end-effector over the run.  An arm other than the PA-10 needs ``pip install neurogaze[arms]``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from services.cli import UserError

__all__ = ["register"]

_MAX_SECONDS = 3600.0
# Animation: one frame every 20 control periods (25 frames/s of simulated time), at a size the
# software renderer draws quickly.
_VIDEO_EVERY = 20
_VIDEO_SIZE = (320, 240)


# The registered arm names, kept here too so that `neurogaze --help` imports neither MuJoCo nor
# Pinocchio; a test checks they equal shared.robot.arms.ARM_NAMES.
ARM_CHOICES = ("pa10", "panda", "xarm7", "ur5", "jaco", "so101")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``robot arms`` and ``robot track`` to the ``neurogaze`` command line."""
    robot = subparsers.add_parser("robot", help="the robot arms: simulator and eq. (25) controller")
    sub = robot.add_subparsers(dest="robot_command", metavar="ROBOT_COMMAND")
    sub.required = True
    arms = sub.add_parser(
        "arms",
        help="list the arms neurogaze can steer",
        description=(
            "List the registered arms: the joints eq. (25) moves, the reach (computed from the "
            "kinematics) and where each description comes from.  Arms other than pa10 need "
            "pip install 'neurogaze[arms]'; without it they are listed as unavailable."
        ),
    )
    arms.add_argument("--json", action="store_true", help="print one JSON object")
    arms.set_defaults(func=_arms)
    track = sub.add_parser(
        "track",
        help="track a reference path in the MuJoCo simulator and report the error",
        description=(
            "Run the eq. (25) controller against a MuJoCo arm (the PA-10 by default) at 500 Hz on a "
            "reference path (reach: a 20 cm minimum-jerk reach out and back; figure8: a 20 x 10 cm "
            "figure-eight; both scaled by the arm's reach over the PA-10's) and report the tracking "
            "error, the joint-limit margin, the controller step time and how far MuJoCo's and "
            "Pinocchio's end-effector positions were apart."
        ),
    )
    track.add_argument("--path", required=True, choices=("reach", "figure8"), help="reference path")
    track.add_argument(
        "--arm", default="pa10", choices=ARM_CHOICES, help="registered arm (default pa10; see `neurogaze robot arms`)"
    )
    track.add_argument("--seconds", required=True, type=float, help="simulated duration (s)")
    track.add_argument("--render", type=Path, metavar="OUT.png", help="write the final frame as PNG")
    track.add_argument(
        "--video", type=Path, metavar="OUT.gif", help="write an animation (.gif or animated .png), 25 frames/s"
    )
    track.add_argument(
        "--no-feedforward",
        action="store_true",
        help="eq. (25) alone, without the velocity feed-forward J+ dZd/dt",
    )
    track.add_argument(
        "--realtime",
        action="store_true",
        help="pace the loop to wall-clock time (asks for SCHED_FIFO scheduling where permitted)",
    )
    track.add_argument("--json", action="store_true", help="print one JSON object")
    track.set_defaults(func=_track)


def _check_output(path: Path | None, flag: str, suffixes: tuple[str, ...]) -> None:
    if path is None:
        return
    if path.suffix.lower() not in suffixes:
        raise UserError(f"{flag}: expected a file name ending in {' or '.join(suffixes)}, got {str(path)!r}")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"{flag}: expected an existing directory for {str(path)!r}, got missing {str(parent)!r}")


def _load_arm(name: str):  # type: ignore[no-untyped-def]
    from shared.robot.arms import ArmsExtraMissing, get_arm

    try:
        return get_arm(name)
    except ArmsExtraMissing as exc:
        raise UserError(f"--arm {name}: {exc}") from exc


def _arms(args: argparse.Namespace) -> int:
    from shared.robot.arms import ARM_NAMES, ArmsExtraMissing, get_arm

    rows: list[dict[str, object]] = []
    for name in ARM_NAMES:
        try:
            summary = get_arm(name).summary()
            summary["available"] = True
        except ArmsExtraMissing as exc:
            summary = {"name": name, "available": False, "reason": str(exc)}
        rows.append(summary)
    if args.json:
        print(json.dumps({"arms": rows}))
        return 0
    for row in rows:
        if not row["available"]:
            print(f"{row['name']:7s} unavailable: {row['reason']}")
            continue
        task, joints = row["task_joints"], row["joints"]
        assert isinstance(task, list) and isinstance(joints, list)
        print(f"{row['name']:7s} {row['title']}: reach {row['reach_m']:.3f} m, elbow {row['elbow']}")
        print(f"{'':7s} eq. (25) on {len(task)} of {len(joints)} joints: {', '.join(task)}")
        print(f"{'':7s} description: {row['source']}")
    return 0


def _track(args: argparse.Namespace) -> int:
    seconds = float(args.seconds)
    if not (math.isfinite(seconds) and 0.0 < seconds <= _MAX_SECONDS):
        raise UserError(f"--seconds: expected a duration in (0, {_MAX_SECONDS:g}] s, got {args.seconds!r}")
    if seconds < 0.004:
        raise UserError(f"--seconds: expected at least two 2 ms control periods (0.004 s), got {seconds!r}")
    _check_output(args.render, "--render", (".png",))
    _check_output(args.video, "--video", (".gif", ".png", ".apng"))

    # Imported here so that `neurogaze --help` does not load MuJoCo and Pinocchio.
    from shared.realtime import request_realtime_priority
    from shared.robot.simulator import Simulator, save_animation, save_png
    from shared.robot.tracking import run_closed_loop
    import numpy as np

    arm = _load_arm(args.arm)
    sim = Simulator(arm=arm)
    fifo = request_realtime_priority() if args.realtime else False
    try:
        result = run_closed_loop(
            args.path,
            seconds,
            feedforward=not args.no_feedforward,
            paced=args.realtime,
            simulator=sim,
            arm=arm,
            frame_every=_VIDEO_EVERY if args.video else None,
            frame_size=_VIDEO_SIZE,
        )
        if args.render:
            frame = sim.render(
                paths=[(result.desired, (0.85, 0.2, 0.1, 1.0)), (result.actual, (0.1, 0.6, 0.2, 1.0))]
            )
            save_png(args.render, frame)
        if args.video:
            save_animation(args.video, result.frames, fps=1.0 / (_VIDEO_EVERY * sim.control_period))
    except RuntimeError as exc:  # the GL backend could not render offscreen
        raise UserError(str(exc)) from exc
    finally:
        sim.close()

    summary = result.summary()
    summary["fk_mujoco_pinocchio_m"] = float(f"{result.fk_disagreement():.3g}")
    summary["feedforward"] = not args.no_feedforward
    summary["realtime"] = bool(args.realtime)
    if args.realtime:
        late_ms = result.lateness[1:] * 1000.0
        summary["realtime_priority"] = fifo
        summary["period_lateness_ms"] = {
            "median": round(float(np.median(late_ms)), 4),
            "p99": round(float(np.percentile(late_ms, 99)), 4),
        }
    summary["render"] = str(args.render) if args.render else None
    summary["video"] = str(args.video) if args.video else None
    if args.json:
        print(json.dumps(summary))
        return 0
    step = summary["controller_step_us"]
    assert isinstance(step, dict)
    law = "eq. (25) + velocity feed-forward" if summary["feedforward"] else "eq. (25) alone"
    print(f"robot track: {summary['arm']}, {summary['path']} for {summary['seconds']:g} s ({summary['steps']} steps at 500 Hz), {law}")
    print(f"  tracking error      RMSE {summary['rmse_mm']:.3f} mm, max {summary['max_error_mm']:.3f} mm")
    print(f"  joint-limit margin  {summary['min_joint_margin_rad']:.3f} rad (smallest over all joints)")
    print(f"  controller step     median {step['median']:.1f} us, p99 {step['p99']:.1f} us")
    print(f"  MuJoCo vs Pinocchio end-effector at most {summary['fk_mujoco_pinocchio_m']:.2g} m apart")
    if args.realtime:
        late = summary["period_lateness_ms"]
        assert isinstance(late, dict)
        sched = "SCHED_FIFO" if summary["realtime_priority"] else "ordinary scheduling"
        print(f"  real time           period start lateness median {late['median']:.3f} ms, p99 {late['p99']:.3f} ms ({sched})")
    if summary["render"]:
        print(f"  frame               {summary['render']}")
    if summary["video"]:
        print(f"  animation           {summary['video']}")
    return 0
