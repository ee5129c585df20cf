"""The controller service's body in this process, on a real Zenoh session over loopback (issue 17, item 3).

Joint states go in on ``robot/joint_state`` (as the simulator publishes them, after announcing the
PA-10 on ``robot/info``), decoded positions on
``decoder/position``; each joint command that comes out on ``robot/command`` is the library's
``ArmController.step`` (eq. 25, :mod:`shared.robot.controller`) of the same target (the workspace
map of the position), joint state and time.

The service reads the time from ``time.monotonic``.  To give the library controller the very same
times, :func:`manual_clock` hands the controller module a clock the test sets (its ``time`` name
only; the bus, the threads and their waits keep the real clock).  While the clock stands, every
command the watchdog timer repeats is a step of zero length, which leaves the controller's state
as it was, so how many of them the timer sends does not change any number compared.
"""

from __future__ import annotations

import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

import services.controller.__main__ as controller_service
from shared import keys, messages
from shared.live.robot import robot_info
from shared.robot.arms import get_arm
from shared.robot.controller import ArmController, ControllerConfig
from shared.robot.workspace import NOMINAL_HAND_POSITION, WorkspaceMap
from tests.services.inprocess import Bus, counters, health_after, running

SESSION = "inproc-controller"
FIRST = 3_000_000
# [controller] max_position_age_s is 0.25 s; a loaded test machine can hold a fresh position back that
# long, so these tests allow 5 s (the age check itself is tested with a position a minute old).
SETTINGS = {"controller.max_position_age_s": 5.0}


class ManualClock:
    """``time.monotonic`` as the test sets it."""

    def __init__(self, t: float) -> None:
        self._t = t
        self._lock = threading.Lock()

    def set(self, t: float) -> None:
        with self._lock:
            self._t = t

    def monotonic(self) -> float:
        with self._lock:
            return self._t


@pytest.fixture
def manual_clock(monkeypatch):
    # Below the watchdog timer's 10 ms threshold from the controller's initial "last target at 0 s",
    # so the timer stays quiet until the test moves the clock on.
    clock = ManualClock(0.0)
    monkeypatch.setattr(controller_service, "time", SimpleNamespace(monotonic=clock.monotonic, time_ns=time.time_ns))
    return clock


def _library():
    """The controller and workspace map of the service's [controller] defaults."""
    ctrl = ArmController(ControllerConfig(k1=50.0, k2=5.0, watchdog_timeout=0.05, feedforward=True))
    return ctrl, WorkspaceMap.from_arm_lengths(human_arm_length=0.676)


def _joint_state():
    arm = get_arm()
    q = np.asarray(arm.q_ref, dtype=float) + np.array([0.05, -0.04, 0.03, 0.06, -0.02, 0.01, 0.02])
    qdot = np.array([0.02, -0.01, 0.0, 0.03, 0.0, -0.02, 0.01])
    js = messages.JointState()
    js.position_rad.extend(q.tolist())
    js.velocity_rad_s.extend(qdot.tolist())
    return js, q, qdot


def _position(index: int, xyz, acq_time_ns: int | None = None):
    p = messages.DecodedPosition(x_m=float(xyz[0]), y_m=float(xyz[1]), z_m=float(xyz[2]), model_version="m")
    p.header.sample_index = index
    p.header.acq_time_ns = time.time_ns() if acq_time_ns is None else acq_time_ns
    p.header.session_id = SESSION
    return p


def _path(n: int) -> np.ndarray:
    """A short reach from the relaxed hand (shoulder frame, metres), 2 ms apart."""
    t = np.arange(n) * 0.002
    return np.asarray(NOMINAL_HAND_POSITION) + np.column_stack(
        [0.04 * np.sin(2 * np.pi * 1.5 * t), 0.06 * t, -0.03 * np.sin(2 * np.pi * 1.0 * t)])


def _v(cmd) -> np.ndarray:
    return np.array(cmd.velocity_rad_s)


class _Arm:
    def __init__(self, bus: Bus) -> None:
        site = bus.site
        self.commands = bus.collect(keys.robot_command(site), messages.JointCommand)
        self.state = bus.publisher(keys.robot_joint_state(site), messages.JointState)
        self.positions = bus.publisher(keys.decoder_position(site), messages.DecodedPosition)
        self.events = bus.publisher(keys.session_events(site), messages.SessionEvent)
        self._info = bus.publisher(keys.robot_info(site), messages.RobotInfo)

    def put_state(self, js) -> None:
        """The robot's joint state, announced first as the PA-10 (the simulator announces its arm on
        robot/info; the controller commands nothing before it knows the robot is its arm)."""
        self._info.put(robot_info(get_arm()))
        self.state.put(js)

    def command_for(self, index: int):
        got = self.commands.wait_for(lambda cs: any(c.header.sample_index == index for c in cs),
                                     what=f"the command of sample {index}")
        return next(c for c in got if c.header.sample_index == index)


def test_each_position_is_commanded_as_the_library_controller_steps_and_the_watchdog_stops(manual_clock):
    ctrl, workspace = _library()
    js, q, qdot = _joint_state()
    path = _path(25)
    times = [0.004 + 0.002 * i for i in range(len(path))]
    with Bus() as bus:
        arm = _Arm(bus)
        with running("controller", controller_service.run, bus, SETTINGS) as svc:
            arm.put_state(js)  # before the positions, on the same link: in the ring when they come
            for i, (xyz, t) in enumerate(zip(path, times)):
                manual_clock.set(t)
                arm.positions.put(_position(FIRST + i, xyz))
                cmd = arm.commands.wait_count(i + 1)[i]
                want = ctrl.step(workspace.to_robot_point(*xyz), q, qdot, t)
                assert cmd.header.sample_index == FIRST + i and cmd.header.session_id == SESSION
                assert not cmd.stop and cmd.reason == "" and ctrl.mode.name == "TRACKING"
                np.testing.assert_array_equal(_v(cmd), want)
            n, last, t_last = len(path), FIRST + len(path) - 1, times[-1]
            # The service reads the clock once more after publishing a command, to note when its
            # target came; the health reply comes after that handler returned, so the clock moves
            # on only once the last target's time is noted as t_last.
            health_after(svc)

            # 30 ms without a position: the timer commands on its own, still tracking the last target.
            manual_clock.set(t_last + 0.030)
            hold = ctrl.step(None, q, qdot, t_last + 0.030)
            assert ctrl.mode.name == "TRACKING"
            first = arm.commands.wait_count(n + 1)[n]
            assert not first.stop and first.reason == ""
            np.testing.assert_array_equal(_v(first), hold)
            # 60 ms: past the 50 ms watchdog, the smooth stop; then down to rest, 8 ms at a time.
            # Each new time gives one new command (the repeats at a standing clock are equal to it).
            # Commands come in the order the service stepped: look only after the previous step's.
            ramp, previous, after = [], hold, n + 1

            def changed(c) -> bool:
                return c.stop and not np.array_equal(_v(c), previous)

            for k, t in enumerate([t_last + 0.060 + 0.008 * j for j in range(60)]):
                manual_clock.set(t)
                want = ctrl.step(None, q, qdot, t)
                assert ctrl.mode.name == "STOPPING"
                got = arm.commands.wait_for(lambda cs: any(map(changed, cs[after:])), what=f"ramp step {k}")
                after = next(i for i in range(after, len(got)) if changed(got[i]))
                np.testing.assert_array_equal(_v(got[after]), want)
                ramp.append(want)
                previous, after = want, after + 1
                if not np.any(want):
                    break
            t_rest = t
            timer = arm.commands.snapshot()[n:]
            # A fresh target resumes tracking: its first step has zero length (the clock stands), the next 2 ms.
            resume = [(FIRST + 1000, path[-1], t_rest), (FIRST + 1001, path[-2], t_rest + 0.002)]
            for index, xyz, t in resume:
                manual_clock.set(t)
                arm.positions.put(_position(index, xyz))
                cmd = arm.command_for(index)
                want = ctrl.step(workspace.to_robot_point(*xyz), q, qdot, t)
                assert not cmd.stop and cmd.reason == "" and ctrl.mode.name == "TRACKING"
                np.testing.assert_array_equal(_v(cmd), want)
            health = health_after(svc)
    assert len(ramp) > 3 and not np.any(ramp[-1])
    assert [float(np.abs(r).max()) for r in ramp] == sorted((float(np.abs(r).max()) for r in ramp), reverse=True)
    holding = [c for c in timer if not c.stop]
    stopping = [c for c in timer if c.stop]
    assert holding and all(np.array_equal(_v(c), hold) and c.reason == "" for c in holding)
    assert all(c.reason == "stopping" for c in stopping)
    assert timer.index(stopping[0]) == len(holding)  # no tracking command after the stop began
    assert {c.header.sample_index for c in timer} == {last}  # the timer's commands name the last target
    assert not any(c.header.acq_time_ns for c in timer)  # and carry no acquisition stamp (no EEG sample)
    c = counters(health)
    assert c.get("no_joint_state", 0) == 0 and c.get("stale_positions", 0) == 0


def test_the_watchdog_stops_the_arm_50_ms_after_the_last_position_on_the_real_clock():
    js, _, _ = _joint_state()
    with Bus() as bus:
        arm = _Arm(bus)
        with running("controller", controller_service.run, bus, SETTINGS):
            arm.put_state(js)
            sent = time.monotonic()
            arm.positions.put(_position(FIRST, NOMINAL_HAND_POSITION))
            first = arm.command_for(FIRST)
            got = arm.commands.wait_for(lambda cs: any(c.stop and c.reason == "stopping" for c in cs),
                                        what="the watchdog's stop")
            stopped = time.monotonic()
    assert not first.stop
    after = got[got.index(first) + 1:]
    k = next(i for i, c in enumerate(after) if c.stop)
    assert all(not c.stop for c in after[:k])  # holding the target until the watchdog fired
    # The service steps on this process's monotonic clock, so its 50 ms are these 50 ms.
    assert stopped - sent > 0.050


def test_an_emergency_stop_latches_until_released():
    js, _, _ = _joint_state()

    def estop(latched: bool):
        e = messages.SessionEvent(kind=messages.EventKind.MARKER, detail_json=json.dumps({"estop": latched}))
        e.header.session_id = SESSION
        return e

    with Bus() as bus:
        arm = _Arm(bus)
        with running("controller", controller_service.run, bus, SETTINGS) as svc:
            arm.put_state(js)
            arm.positions.put(_position(FIRST, NOMINAL_HAND_POSITION))
            assert not arm.command_for(FIRST).stop
            arm.events.put(estop(True))
            svc.log.wait("emergency stop")
            arm.positions.put(_position(FIRST + 1, NOMINAL_HAND_POSITION))
            latched = arm.command_for(FIRST + 1)
            arm.events.put(estop(False))
            svc.log.wait("emergency stop", count=2)
            arm.positions.put(_position(FIRST + 2, NOMINAL_HAND_POSITION))
            released = arm.command_for(FIRST + 2)
    assert latched.stop and latched.reason == "emergency_stop"
    assert not released.stop and released.reason == ""
    assert [r.latched for r in svc.log.named("emergency stop")] == [True, False]


def test_stale_and_non_finite_positions_are_counted_and_never_commanded():
    js, _, _ = _joint_state()
    with Bus() as bus:
        arm = _Arm(bus)
        with running("controller", controller_service.run, bus, SETTINGS) as svc:
            arm.put_state(js)
            arm.positions.put(_position(FIRST, NOMINAL_HAND_POSITION, acq_time_ns=time.time_ns() - 60_000_000_000))
            arm.positions.put(_position(FIRST + 1, (float("nan"), 0.0, 0.0)))
            arm.positions.put(_position(FIRST + 2, NOMINAL_HAND_POSITION))
            fresh = arm.command_for(FIRST + 2)
            health = health_after(svc)
            got = arm.commands.snapshot()
    assert not fresh.stop
    assert not any(c.header.sample_index in (FIRST, FIRST + 1) for c in got)
    c = counters(health)
    assert c["stale_positions"] == 1 and c["non_finite_positions"] == 1
