"""``python -m services.simulator`` / ``neurogaze simulator [--arm NAME]``.

Steps the MuJoCo model of the arm of ``[robot] arm`` (``--arm`` wins; the PA-10 by default:
:class:`shared.robot.simulator.Simulator`, :mod:`shared.robot.arms`) every 2 ms of wall-clock time,
applying the newest joint velocity command (a ring of one: only the newest matters to an actuator),
and publishes the joint state and the end-effector position after each step.  If no command has
arrived for ``[simulator] command_timeout_s`` (the controller died), the joints are commanded to zero
velocity: a last resort behind the controller's own smooth-stop watchdog.  ``[simulator] realtime =
false`` steps as fast as possible (for tests of the physics alone).  It announces its arm on
``robot/info`` at start and four times a second (:func:`shared.live.robot.robot_info`); a command of
another joint count is refused, counted (``bad_commands``) and logged with both counts.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from shared import keys, messages
from shared.service import QueuePolicy, Service, service_main, service_parser

NAME = "simulator"
# Steps between two robot/info announcements (0.25 s at 500 Hz): a controller (re)started waits at
# most this long to learn the arm before it commands.
_INFO_EVERY = 125


def run(svc: Service, _args: Any) -> int:
    from shared.live.robot import configured_arm, robot_info
    from shared.realtime import request_realtime_priority
    from shared.robot.simulator import RealTimePacer

    site = svc.site
    cfg = svc.config.section("simulator")
    arm = configured_arm(svc.config)
    sim = arm.simulator()
    period = sim.control_period
    info = robot_info(arm)
    info_pub = svc.publisher(keys.robot_info(site), messages.RobotInfo)
    svc.log.info("arm", extra={"arm": arm.name, "joints": list(arm.joints), "description": arm.source})
    bad = {"n": 0}
    timeout_ns = int(float(cfg["command_timeout_s"]) * 1e9)
    latest: dict[str, Any] = {"cmd": np.zeros(sim.nu), "at": 0}
    state_pub = svc.publisher(keys.robot_joint_state(site), messages.JointState)
    # Not express, and published first: it rides in one batch with the joint state (express) after it.
    ee_pub = svc.publisher(keys.robot_ee_state(site), messages.EndEffectorState, express=False)

    def on_command(msg: Any) -> None:
        v = np.fromiter(msg.velocity_rad_s, dtype=np.float64)
        if v.shape != (sim.nu,) or not np.all(np.isfinite(v)):
            svc.stats.count("bad_commands")
            bad["n"] += 1
            if bad["n"] <= 5 or bad["n"] % 1000 == 0:
                why = (f"{v.size} joint velocities, the {arm.name} has {sim.nu} joints" if v.shape != (sim.nu,)
                       else "a velocity that is not finite")
                svc.log.error("joint command refused", extra={"reason": why, "bad_commands": bad["n"]})
            return
        latest["cmd"], latest["at"] = v, time.monotonic_ns()

    # Inline: the handler only keeps the newest command, so it is newest-only without a thread hop.
    svc.subscribe(keys.robot_command(site), messages.JointCommand, on_command, policy=QueuePolicy.INLINE)
    if bool(cfg["realtime"]) and bool(cfg["realtime_priority"]):
        request_realtime_priority()

    def loop() -> None:
        # No spin before each deadline: sleeping alone starts a step 0.05-0.1 ms late, which the
        # absolute deadlines keep from accumulating, while even a 0.1 ms spin cost 5 % of a core.
        pacer = RealTimePacer(period, spin=0.0) if bool(cfg["realtime"]) else None
        k = 0
        stopped_for_timeout = False
        while not svc.stopping.is_set():
            if pacer is not None:
                late = pacer.wait()
                if late > period:
                    svc.stats.count("late_steps")
            cmd = latest["cmd"]
            if time.monotonic_ns() - latest["at"] > timeout_ns:
                if not stopped_for_timeout and latest["at"]:
                    svc.log.warning("no joint commands: holding the arm", extra={"timeout_s": timeout_ns / 1e9})
                stopped_for_timeout = True
                cmd = np.zeros(sim.nu)
            else:
                stopped_for_timeout = False
            state = sim.step(cmd)
            now = time.time_ns()
            if k % _INFO_EVERY == 0:  # at start and four times a second, for receivers that join late
                info.header.sample_index, info.header.acq_time_ns = k, now
                info_pub.put(info)
            if ee_pub.wanted:  # read by the recorder and the live view only
                ee = messages.EndEffectorState(x_m=float(state.end_effector[0]), y_m=float(state.end_effector[1]),
                                               z_m=float(state.end_effector[2]), qw=1.0,
                                               sim_time_ns=int(state.time * 1e9))
                ee.header.sample_index, ee.header.acq_time_ns = k, now
                ee_pub.put(ee)
            js = messages.JointState(sim_time_ns=int(state.time * 1e9))
            js.position_rad.extend(state.q.tolist())
            js.velocity_rad_s.extend(state.qdot.tolist())
            js.header.sample_index, js.header.acq_time_ns = k, now
            state_pub.put(js)
            k += 1

    return svc.run(loop)


def parser() -> Any:
    """The service shell's flags and ``--arm``."""
    from shared.robot.names import ARM_NAMES  # the names alone: --help loads neither MuJoCo nor Pinocchio

    p = service_parser(NAME, "Simulate the arm in MuJoCo at 500 Hz, driven by the controller's joint velocities.")
    p.add_argument("--arm", choices=ARM_NAMES, help="the arm to simulate (default: [robot] arm of the configuration, pa10)")
    return p


def main(argv: list[str] | None = None) -> int:
    from shared.live.robot import arm_overrides, configured_arm_name

    return service_main(NAME, run, argv, parser=parser(), overrides=arm_overrides, check_config=configured_arm_name)


if __name__ == "__main__":
    sys.exit(main())
