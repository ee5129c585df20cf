"""``python -m services.simulator`` / ``neurogaze simulator``.

Steps the MuJoCo PA-10 (:class:`shared.robot.simulator.Simulator`) every 2 ms of wall-clock time,
applying the newest joint velocity command (a ring of one: only the newest matters to an actuator),
and publishes the joint state and the end-effector position after each step.  If no command has
arrived for ``[simulator] command_timeout_s`` (the controller died), the joints are commanded to zero
velocity: a last resort behind the controller's own smooth-stop watchdog.  ``[simulator] realtime =
false`` steps as fast as possible (for tests of the physics alone).
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np

from shared import keys, messages
from shared.service import QueuePolicy, Service, service_main

NAME = "simulator"


def run(svc: Service, _args: Any) -> int:
    from shared.realtime import request_realtime_priority
    from shared.robot.simulator import RealTimePacer, Simulator

    site = svc.site
    cfg = svc.config.section("simulator")
    sim = Simulator()
    period = sim.control_period
    timeout_ns = int(float(cfg["command_timeout_s"]) * 1e9)
    latest: dict[str, Any] = {"cmd": np.zeros(sim.nu), "at": 0}
    state_pub = svc.publisher(keys.robot_joint_state(site), messages.JointState)
    # Not express, and published first: it rides in one batch with the joint state (express) after it.
    ee_pub = svc.publisher(keys.robot_ee_state(site), messages.EndEffectorState, express=False)

    def on_command(msg: Any) -> None:
        v = np.fromiter(msg.velocity_rad_s, dtype=np.float64)
        if v.shape != (sim.nu,) or not np.all(np.isfinite(v)):
            svc.stats.count("bad_commands")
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


def main(argv: list[str] | None = None) -> int:
    return service_main(NAME, run, argv)


if __name__ == "__main__":
    sys.exit(main())
