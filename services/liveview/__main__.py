"""``python -m services.liveview`` / ``neurogaze liveview``: the streams a person watches, served to Foxglove.

Serves raw and filtered EEG, the PCA inputs, decoded vs. actual position and the robot over
Foxglove's WebSocket protocol (``foxglove-sdk``): open Foxglove and connect to
``ws://HOST:PORT`` (``--host``/``--port``, 127.0.0.1:8765 by default).  Topics and plot paths are in
:mod:`services.liveview.view`.

Why it cannot slow the real-time chain:

* it subscribes to a stream only while a Foxglove client watches a topic made from it (checked every
  tick): started and unwatched, it takes nothing from the bus;
* every subscription is a **ring** (newest kept, oldest dropped and counted): Zenoh's threads only
  push into it and never wait for this process, so the publishers' blocking congestion control never
  sees the live view as a slow consumer;
* messages are decoded and converted on the display loop's own thread, ``--tick-hz`` times a second
  (25 by default), draining what arrived; a ring holds two ticks of a 500 Hz stream, so normally
  nothing is dropped, and if the view falls behind it drops display samples, never delays others;
* the 500 Hz streams are shown as block means of ``--decimate`` samples (10: 50 points a second),
  the robot as its newest state per tick;
* the Foxglove server keeps at most ``--backlog`` messages per client and drops the oldest for a slow
  client;
* it runs at niceness ``--nice`` (10), so that, where the view and the chain compete for a core, the
  scheduler serves the chain first.

The 3D scene draws the arm the robot announces on ``robot/info`` (its joints as a stick figure from
the arm's own kinematics, :mod:`shared.robot.arms`), switching when the announcement changes; until
one comes, the arm of ``[robot] arm``.  ``--arm NAME`` draws that arm whatever is announced (and
logs a warning when the robot announces another).

It is a separate service, off unless started (``neurogaze up --view`` starts it beside the others).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from typing import Any

from shared import keys, messages
from services.liveview.options import check_arguments
from services.liveview.options import parser as options_parser
from shared.service import ConfigError, QueuePolicy, Service, run_service

NAME = "liveview"
SAMPLE_RATE_HZ = 500.0


def parser(prog: str = "python -m services.liveview") -> argparse.ArgumentParser:
    """Every flag of ``python -m services.liveview``: the service shell's and :func:`add_arguments`'."""
    return options_parser(prog, __doc__)


def _drain(sub: Any) -> list[Any]:
    out = []
    while True:
        msg = sub.poll()
        if msg is None:
            return out
        out.append(msg)


def run(svc: Service, args: argparse.Namespace) -> int:
    import foxglove

    from services.liveview.arm import ArmFollower
    from services.liveview.view import LiveView

    # On a machine of two cores the view competes with the chain for CPU, not only for the bus: a
    # higher niceness lets the scheduler serve the services first whenever both want a core.
    if args.nice:
        os.nice(args.nice)
    site = svc.site
    period = 1.0 / args.tick_hz
    # Two ticks of a 500 Hz stream: nothing dropped while the loop keeps time, the newest kept if not.
    capacity = max(64, int(math.ceil(2 * SAMPLE_RATE_HZ * period)))
    ring = QueuePolicy.RING

    # stream -> (key, message type, ring capacity, the topics shown from it)
    streams: dict[str, tuple[str, Any, int, tuple[str, ...]]] = {
        "eeg": (keys.eeg_raw(site), messages.EegBlock, capacity, ("/eeg/raw", "/eeg/filtered")),
        "tracker": (keys.tracker_raw(site), messages.TrackerBlock, capacity, ("/position/actual",)),
        "features": (keys.features(site), messages.Features, capacity, ("/features",)),
        "decoded": (keys.decoder_position(site), messages.DecodedPosition, capacity, ("/position/decoded",)),
        "joint_state": (keys.robot_joint_state(site), messages.JointState, 1, ("/robot/joints", "/robot/scene")),
        "ee": (keys.robot_ee_state(site), messages.EndEffectorState, 1, ("/robot/end_effector", "/robot/scene")),
        "target": (keys.robot_target(site), messages.RobotTarget, 1, ("/robot/target", "/robot/scene")),
    }
    # The stream descriptions (1 Hz) are always taken, so their topics exist before anyone watches.
    infos = {s: svc.subscribe(keys.stream_info(site, s), messages.StreamInfo, None, policy=ring, capacity=1)
             for s in ("eeg", "emg", "tracker")}
    robot_info = svc.subscribe(keys.robot_info(site), messages.RobotInfo, None, policy=ring, capacity=1)
    fixed_arm = args.arm
    default_arm = fixed_arm or str(svc.config.get("robot.arm"))  # checked by serve() before the bus opened
    active: dict[str, Any] = {}

    try:
        server = foxglove.start_server(name=f"neurogaze {site}", host=args.host, port=args.port,
                                       message_backlog_size=args.backlog)
    except Exception as exc:  # a port in use, an address not on this host
        raise ConfigError(f"cannot serve Foxglove on {args.host}:{args.port}: {exc}") from None
    view = LiveView(args.decimate, arm=default_arm)
    svc.log.info("drawing arm", extra={"arm": default_arm, "fixed": fixed_arm is not None})
    follow_arm = ArmFollower(view, fixed_arm, svc.log, svc.stats)
    url = f"ws://{args.host}:{server.port}"
    svc.log.info("serving foxglove", extra={"url": url, "port": server.port, "tick_hz": args.tick_hz,
                                            "decimate": args.decimate, "ring_capacity": capacity})
    svc.stats.set("port", float(server.port))

    failures: dict[str, int] = {}

    def guarded(stream: str, show: Any, *inputs: Any) -> None:
        # A message the view cannot show (an odd shape that passed the bus checks) costs that tick's
        # display of one stream, counted and logged, never the service.
        try:
            show(*inputs)
        except Exception as exc:
            svc.stats.count("display_errors")
            failures[stream] = failures.get(stream, 0) + 1
            if failures[stream] <= 5 or failures[stream] % 1000 == 0:
                svc.log.error("display failed", extra={"stream": stream, "error": str(exc), "count": failures[stream]})

    def follow_watchers() -> None:
        # Subscribe to a stream only while a Foxglove client watches a topic made from it: nobody
        # watching costs the bus and this host nothing.  (Undeclared, the ring's stats stay; what
        # passed meanwhile shows as superseded, as a ring's drops do.)
        changed = False
        for name, (key, kind, size, topics) in streams.items():
            wanted = view.watched(topics)
            if wanted and name not in active:
                active[name] = svc.subscribe(key, kind, None, policy=ring, capacity=size)
                changed = True
            elif not wanted and name in active:
                svc.unsubscribe(active.pop(name))
                changed = True
        if changed:
            svc.stats.set("watched_streams", float(len(active)))
            svc.log.info("watching", extra={"streams": sorted(active)})

    def drained(name: str) -> list[Any]:
        return _drain(active[name]) if name in active else []

    def newest(name: str) -> Any | None:
        return active[name].latest() if name in active else None

    def loop() -> None:
        next_tick = time.monotonic()
        svc.stats.set("watched_streams", 0.0)
        while not svc.stopping.is_set():
            started = time.perf_counter()
            follow_watchers()
            for info_sub in infos.values():
                info = info_sub.latest()
                if info is not None:
                    guarded("info", view.info, info)
            guarded("eeg", view.eeg, drained("eeg"))
            guarded("tracker", view.actual, drained("tracker"))
            guarded("features", view.features, drained("features"))
            guarded("decoded", view.decoded, drained("decoded"))
            guarded("arm", follow_arm, robot_info.latest())
            guarded("robot", view.robot, newest("joint_state"), newest("ee"), newest("target"))
            svc.stats.set("display_messages", float(view.logged))
            svc.stats.count("ticks")
            busy = time.perf_counter() - started
            svc.stats.set("tick_busy_ms", busy * 1e3)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < 0:  # behind: skip ticks rather than bunch them up
                svc.stats.count("late_ticks")
                next_tick = time.monotonic()
                delay = 0.0
            svc.stopping.wait(delay)

    try:
        return svc.run(loop)
    finally:
        server.stop()


def serve(args: argparse.Namespace) -> int:
    """Run the live view with parsed flags (of :func:`parser`) until SIGINT/SIGTERM; the exit code.

    :func:`shared.service.run_service` with parsed flags, so that ``neurogaze liveview`` can parse
    them as its own sub-command's.
    """
    from shared.live.robot import configured_arm_name

    return run_service(NAME, run, args, check=check_arguments, check_config=configured_arm_name)


def main(argv: list[str] | None = None) -> int:
    return serve(parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
