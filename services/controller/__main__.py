"""``python -m services.controller`` / ``neurogaze controller [--arm NAME]``.

The arm is ``[robot] arm`` of the configuration (``--arm`` wins; the PA-10 by default): its eq. (25)
controller and workspace map (:mod:`shared.robot.arms`).  Every decoded position is mapped into the robot's workspace (:class:`shared.robot.workspace.WorkspaceMap`)
and turned at once into a joint velocity command by eq. (25) (:class:`shared.robot.controller.ArmController`)
with the newest joint state, so the command leaves within one hop of the decoded sample and carries
its acquisition stamps (latency is measured from the EEG sample to the simulator).  A timer (every
10 ms while positions flow; every 2 ms once none came for 10 ms) keeps commanding when positions
stop: the controller's watchdog then brings the arm to a smooth stop after ``watchdog_timeout``
(50 ms).  A :class:`SessionEvent` marker with ``detail_json``
``{"estop": true}`` on ``session/events`` latches the emergency stop (``{"estop": false}`` releases it).
A position older than ``max_position_age_s`` (from its acquisition stamp) is dropped and counted, not
commanded: after a network cut the positions queued meanwhile arrive in a burst, seconds old.
Joint states are newest-only: they wait in a Zenoh ring of one, and each command reads the newest
(an old state is worth nothing to a controller).  So no Python runs per joint state, only per command
(500 callbacks a second fewer on the controller's receiving thread), and a state replaced before it
was read is counted as ``superseded`` in health, not as lost.

The arms must agree: the robot announces its arm on ``robot/info`` (four times a second).  Until
an announcement has come the controller commands nothing (counted as ``no_robot_info``: the PA-10,
Panda and xArm7 all have seven joints, so a joint state alone does not tell them apart); while the
newest names another arm it commands nothing, logs an error saying both arms
(:func:`shared.live.robot.arm_mismatch`) and counts ``arm_mismatch``; a joint state of another
length is refused too (``bad_joint_states``).  Not commanding is the safe side: the robot's own
command timeout then holds it still.  It commands as soon as they agree.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from typing import Any

from shared import keys, messages
from shared.service import QueuePolicy, Service, service_main, service_parser

NAME = "controller"
# While positions arrive, the watchdog thread looks every this many control periods (10 ms), and
# commands on its own once the newest position is that old.
_FLOWING_CHECK = 5


def run(svc: Service, _args: Any) -> int:
    from shared.live.robot import RobotGate, configured_arm
    from shared.robot.controller import ControllerConfig

    site = svc.site
    cfg = svc.config.section("controller")
    arm = configured_arm(svc.config)
    controller = arm.controller(ControllerConfig(k1=float(cfg["k1"]), k2=float(cfg["k2"]),
                                                 watchdog_timeout=float(cfg["watchdog_timeout_s"]),
                                                 feedforward=bool(cfg["feedforward"])))
    workspace = arm.workspace_map(human_arm_length=float(cfg["human_arm_length_m"]))
    svc.log.info("arm", extra={"arm": arm.name, "joints": list(arm.joints), "task_joints": list(arm.task_joints)})
    gate = RobotGate(arm)  # the robot must be this arm before anything is commanded
    info_sub: Any = None  # set below, before any command can run
    refused = {"n": 0}
    max_age_ns = int(float(cfg["max_position_age_s"]) * 1e9)
    stale = {"n": 0}
    lock = threading.Lock()
    joint_sub: Any = None  # set below, before any command can run
    last_target = {"t": 0.0, "index": 0, "session": ""}
    # Not express: the target rides in one batch with the command published right after it.
    target_pub = svc.publisher(keys.robot_target(site), messages.RobotTarget, express=False)
    command_pub = svc.publisher(keys.robot_command(site), messages.JointCommand)

    def command(target: tuple[float, float, float] | None, header: Any | None) -> None:
        # The robot's newest announcement and joint state since the last command, if any.
        blocked = gate.update(info_sub.latest(), joint_sub.latest)
        if gate.agreed:
            svc.log.info("the robot announces this arm", extra={"arm": arm.name})
            refused["n"] = 0
        if blocked:
            svc.stats.count(blocked)
            if blocked in ("arm_mismatch", "bad_joint_states"):
                refused["n"] += 1
                if refused["n"] <= 5 or refused["n"] % 1000 == 0:
                    why = gate.why if blocked == "arm_mismatch" else gate.why_state
                    svc.log.error("not commanding: the robot is another arm",
                                  extra={"reason": why, "arm": arm.name, "refused": refused["n"]})
            return
        q, qdot = gate.q, gate.qdot
        now = time.monotonic()
        qd = controller.step(target, q, qdot, now)
        mode = controller.mode.name.lower()
        msg = messages.JointCommand(stop=mode != "tracking", reason="" if mode == "tracking" else mode)
        msg.velocity_rad_s.extend(qd.tolist())
        h = msg.header
        if header is not None:  # the latency path: stamps of the EEG sample behind this target
            h.sample_index, h.acq_time_ns = header.sample_index, header.acq_time_ns
            if header.session_id:
                h.session_id = header.session_id
        else:
            h.sample_index = last_target["index"]
        command_pub.put(msg)

    def on_position(msg: Any) -> None:
        if max_age_ns and msg.header.acq_time_ns:
            age_ns = time.time_ns() - msg.header.acq_time_ns
            if age_ns > max_age_ns:
                svc.stats.count("stale_positions")
                stale["n"] += 1
                if stale["n"] <= 10 or stale["n"] % 1000 == 0:
                    svc.log.warning("stale position dropped", extra={"age_s": round(age_ns / 1e9, 3),
                                                                     "sample_index": msg.header.sample_index,
                                                                     "stale_total": stale["n"]})
                return
        x, y, z = msg.x_m, msg.y_m, msg.z_m
        if not math.isfinite(x + y + z):  # finite only if every coordinate is
            svc.stats.count("non_finite_positions")
            return
        target = workspace.to_robot_point(x, y, z)
        with lock:
            if target_pub.wanted:  # read by the recorder and the live view only
                t = messages.RobotTarget(x_m=target[0], y_m=target[1], z_m=target[2])
                t.header.sample_index, t.header.acq_time_ns = msg.header.sample_index, msg.header.acq_time_ns
                t.header.session_id = msg.header.session_id
                target_pub.put(t)
            command(target, msg.header)
            last_target.update(t=time.monotonic(), index=msg.header.sample_index)

    def on_event(msg: Any) -> None:
        if msg.kind != messages.EventKind.MARKER or not msg.detail_json:
            return
        try:
            detail = json.loads(msg.detail_json)
        except ValueError:
            return
        if isinstance(detail, dict) and "estop" in detail:
            with lock:
                if detail["estop"]:
                    controller.emergency_stop()
                else:
                    controller.release_emergency_stop()
            svc.log.warning("emergency stop", extra={"latched": bool(detail["estop"])})

    # No handler: Zenoh keeps the newest state in the ring; command() reads it under ``lock``.
    joint_sub = svc.subscribe(keys.robot_joint_state(site), messages.JointState, None,
                              policy=QueuePolicy.RING, capacity=1)
    info_sub = svc.subscribe(keys.robot_info(site), messages.RobotInfo, None, policy=QueuePolicy.RING, capacity=1)
    svc.subscribe(keys.decoder_position(site), messages.DecodedPosition, on_position, policy=QueuePolicy.INLINE)  # the real-time path: no thread hop
    svc.subscribe(keys.session_events(site), messages.SessionEvent, on_event)
    period = float(controller.config.period)

    def watchdog_loop() -> None:
        # Keep commanding while no positions come, so the watchdog's smooth stop reaches the arm.
        # While positions flow each one is commanded at once, so look only every few periods (a
        # wake-up every 2 ms cost more CPU than the commands themselves); once they stop, command
        # every period.  The arm meanwhile holds the last command for at most that long.
        wait = period
        while not svc.stopping.wait(wait):
            with lock:
                since = time.monotonic() - last_target["t"]
                # Positions stopped (not merely late: on a loaded 2-core machine they come in small
                # bunches, and a threshold of one or two periods commanded ~140 extra times a second).
                if since >= _FLOWING_CHECK * period:
                    command(None, None)
                    wait = period
                else:
                    wait = max(period, _FLOWING_CHECK * period - since)

    return svc.run(watchdog_loop)


def parser() -> Any:
    """The service shell's flags and ``--arm``."""
    from shared.robot.names import ARM_NAMES  # the names alone: --help loads neither MuJoCo nor Pinocchio

    p = service_parser(NAME, "Turn decoded positions into joint velocity commands by eq. (25).")
    p.add_argument("--arm", choices=ARM_NAMES, help="the arm to steer (default: [robot] arm of the configuration, pa10)")
    return p


def main(argv: list[str] | None = None) -> int:
    from shared.live.robot import arm_overrides, configured_arm_name

    return service_main(NAME, run, argv, parser=parser(), overrides=arm_overrides, check_config=configured_arm_name)


if __name__ == "__main__":
    sys.exit(main())
