"""The eq. (25) controller: the law itself, damping, limits, watchdog, emergency stop (issues 4, 18).

Every test runs on every registered arm (:mod:`shared.robot.arms`); on the PA-10 the numbers are the
ones of issue 4.  Targets given in the PA-10's base frame are carried to another arm by
:func:`_scaled`: the same offset from the shoulder, times the ratio of the reaches.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.robot.arms import ARM_NAMES, Arm, get_arm
from shared.robot.controller import (
    ArmController,
    ControllerConfig,
    ControllerMode,
    damped_pseudo_inverse,
    eq25_reference,
)
from shared.robot.model import JointLimits, Kinematics
from shared.robot.reach import arm_reach
from shared.robot.simulator import Simulator

PERIOD = 0.002


@pytest.fixture(scope="module", params=ARM_NAMES)
def arm(request) -> Arm:
    return get_arm(request.param)


@pytest.fixture(scope="module")
def kin(arm) -> Kinematics:
    return arm.kinematics()


def _scaled(arm: Arm, point) -> np.ndarray:
    """A point given for the PA-10 (m), carried to ``arm``: same direction from the shoulder, scaled."""
    pa10 = get_arm("pa10")
    return arm.shoulder + (np.asarray(point, dtype=float) - pa10.shoulder) * (arm.reach / pa10.reach)


def _unbounded_limits(n: int = 7) -> JointLimits:
    """Limits that never bind, to compare the law itself."""
    return JointLimits(np.full(n, -1e3), np.full(n, 1e3), np.full(n, 1e9), np.full(n, 1e12))


def _gains(kind: str, d: int) -> tuple[object, object]:
    """The gains of the three forms, for d task joints (the PA-10's d = 4 first)."""
    if kind == "scalar":
        return 50.0, 5.0
    if kind == "diagonal":
        return list(np.linspace(40.0, 70.0, d)), list(np.arange(1.0, d + 1.0))
    k1 = 50.0 * np.eye(d)
    k2 = 5.0 * np.eye(d)
    k1[:4, :4] = [[50.0, 5.0, 0, 0], [5.0, 40.0, 0, 0], [0, 0, 30.0, 2.0], [0, 0, 2.0, 45.0]]
    k2[:4, :4] = [[3.0, 1.0, 0, 0], [1.0, 4.0, 0, 0], [0, 0, 2.0, 0], [0, 0, 0, 5.0]]
    return k1, k2


@pytest.mark.parametrize("gains", ["scalar", "diagonal", "full"])
def test_step_is_eq25_plus_feedforward(arm, kin, gains):
    """The fast float implementation equals eq. (25) written plainly with numpy."""
    n, d = arm.n_joints, arm.n_task
    k1, k2 = _gains(gains, d)
    ctrl = ArmController(ControllerConfig(k1=k1, k2=k2, limits=_unbounded_limits(n)), kin, arm=arm)
    cfg = ctrl.config
    rng = np.random.default_rng(0)
    home = arm.q_ref
    scale = arm.reach / get_arm("pa10").reach
    for i in range(50):
        q = home + rng.normal(0, 0.3, n)
        target = kin.forward_kinematics(q) + rng.normal(0, 0.05 * scale, 3)
        velocity = rng.normal(0, 0.2 * scale, 3)
        ctrl.reset()
        cmd = ctrl.step(target, q, np.zeros(n), 0.0, target_velocity=velocity)
        z, jac = kin.position_and_jacobian(q)
        expected = eq25_reference(jac[:, :d], z, target, q, cfg.q_ref, cfg.k1, cfg.k2, velocity,
                                  cfg.manipulability_threshold, cfg.max_damping)
        np.testing.assert_allclose(cmd[:d], expected, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(cmd[d:], cfg.wrist_gain * (cfg.q_ref[d:] - q[d:]), atol=1e-12)
        np.testing.assert_allclose(ctrl.error, target - z, atol=1e-12)


def test_without_feedforward_the_velocity_term_is_absent(arm, kin):
    n, d = arm.n_joints, arm.n_task
    ctrl = ArmController(ControllerConfig(feedforward=False, limits=_unbounded_limits(n)), kin, arm=arm)
    cfg = ctrl.config
    q = arm.q_ref + 0.05
    target = kin.forward_kinematics(q) + 0.01
    cmd = ctrl.step(target, q, np.zeros(n), 0.0, target_velocity=[0.3, 0.0, 0.0])
    z, jac = kin.position_and_jacobian(q)
    expected = eq25_reference(jac[:, :d], z, target, q, cfg.q_ref, cfg.k1, cfg.k2,
                              threshold=cfg.manipulability_threshold, max_damping=cfg.max_damping)
    np.testing.assert_allclose(cmd[:d], expected, atol=1e-9)


def test_feedforward_estimated_from_consecutive_targets(arm, kin):
    n = arm.n_joints
    ctrl = ArmController(ControllerConfig(limits=_unbounded_limits(n)), kin, arm=arm)
    q = arm.q_ref
    start = kin.forward_kinematics(q)
    ctrl.step(start, q, np.zeros(n), 0.0)
    ctrl.step(start + [0.001, -0.002, 0.0005], q, np.zeros(n), PERIOD)
    np.testing.assert_allclose(ctrl.target_velocity, np.array([0.001, -0.002, 0.0005]) / PERIOD, rtol=1e-9)


def test_bunched_targets_keep_the_last_velocity_estimate(arm, kin):
    n = arm.n_joints
    ctrl = ArmController(kinematics=kin, arm=arm)
    q = arm.q_ref
    start = kin.forward_kinematics(q)
    ctrl.step(start, q, np.zeros(n), 0.0)
    ctrl.step(start + [0.0004, 0.0, 0.0], q, np.zeros(n), PERIOD)
    estimate = ctrl.target_velocity
    ctrl.step(start + [0.0005, 0.0, 0.0], q, np.zeros(n), PERIOD + 1e-5)  # 10 us later
    assert ctrl.target_velocity == estimate
    # After a gap longer than the watchdog there is no history to difference.
    ctrl.step(start, q, np.zeros(n), 1.0)
    assert ctrl.target_velocity == (0.0, 0.0, 0.0)


def test_damped_pseudo_inverse_is_moore_penrose_away_from_singularities(arm, kin):
    jac = kin.position_jacobian(arm.q_ref)[:, : arm.n_task]
    w0, lam = arm.manipulability_threshold, arm.max_damping
    np.testing.assert_allclose(damped_pseudo_inverse(jac, w0, lam), np.linalg.pinv(jac), atol=1e-12)
    # Right inverse, as in the paper: J J+ = I.
    np.testing.assert_allclose(jac @ damped_pseudo_inverse(jac, w0, lam), np.eye(3), atol=1e-12)


def test_stretched_out_arm_is_handled_without_blowing_up(arm, kin):
    """The farthest posture is the stretched-out singularity: J loses rank (the PA-10's q = 0: rank 1)."""
    n, d = arm.n_joints, arm.n_task
    q = arm.stretched_configuration
    jac = kin.position_jacobian(q)[:, :d]
    rank = np.linalg.matrix_rank(jac, tol=1e-9)
    assert rank <= 2
    if arm.name == "pa10":
        np.testing.assert_array_equal(q, np.zeros(7))
        assert rank == 1  # S1 and S3 both turn about the straight arm
    ctrl = ArmController(ControllerConfig(limits=_unbounded_limits(n)), kin, arm=arm)
    target = _scaled(arm, [0.5, -0.2, 0.9])
    cmd = ctrl.step(target, q, np.zeros(n), 0.0)
    assert ctrl.manipulability < 1e-6 * ctrl.config.manipulability_threshold
    assert ctrl.damping == pytest.approx(ctrl.config.max_damping**2, rel=1e-5)
    assert np.all(np.isfinite(cmd))
    # Damping bounds |J+ e| by |e| / (2 lambda_max); the posture term adds at most |K2 (q_r - q)|.
    bound = np.linalg.norm(target - kin.forward_kinematics(q)) / (2 * ctrl.config.max_damping) * 50.0
    assert np.linalg.norm(cmd[:d]) <= bound + 5.0 * np.linalg.norm(ctrl.config.q_ref[:d] - q[:d]) + 5.0 * np.linalg.norm(q[:d])
    # The undamped pseudo-inverse would not even exist here.
    assert np.linalg.cond(jac @ jac.T) > 1e12


def test_singular_start_in_the_simulator_recovers_and_reaches(arm, kin):
    """From the stretched-out posture (the PA-10's q = 0) to a target it can reach."""
    if arm.name == "pa10":
        q0 = arm.stretched_configuration
        target = np.array([0.55, -0.15, 0.95])
    else:
        # The stretched-out posture nearest q_r, 0.3 rad inside the limits (the farthest one may lean
        # on a stop, as the Jaco's shoulder does).
        lower, upper = arm.limits.lower + 0.3, arm.limits.upper - 0.3
        _, q0 = arm_reach(kin, arm.shoulder, arm.q_ref, arm.n_task, lower, upper, start=arm.q_ref[: arm.n_task])
        jac = kin.position_jacobian(q0)[:, : arm.n_task]
        assert math.sqrt(max(np.linalg.det(jac @ jac.T), 0.0)) < 1e-3 * arm.manipulability_threshold
        # Where the posture halfway back to q_r puts the tool: reachable by construction.
        target = kin.forward_kinematics(q0 + 0.5 * (arm.q_ref - q0))
    sim = Simulator(q0=q0, arm=arm)
    ctrl = ArmController(arm=arm)
    limits = arm.limits
    state = sim.reset()
    commands = []
    for _ in range(2500):  # 5 s
        cmd = ctrl.step(target, state.q, state.qdot, state.time)
        commands.append(cmd)
        state = sim.step(cmd)
    commands = np.array(commands)
    assert np.all(np.isfinite(commands))
    assert np.abs(commands).max() <= limits.velocity.max() + 1e-12
    assert np.linalg.norm(state.end_effector - target) < 1e-3
    assert ctrl.manipulability > ctrl.config.manipulability_threshold  # it left the singularity


@pytest.mark.parametrize(
    "target",
    [(3.0, -2.0, -1.0), (-2.0, 0.5, 3.0), (0.5, 0.0, -0.5), (0.0, 0.0, 0.317)],
    ids=["far-front-below", "far-behind-above", "under-the-floor", "inside-the-shoulder"],
)
def test_limits_never_exceeded_for_targets_outside_the_workspace(arm, target):
    n = arm.n_joints
    sim = Simulator(arm=arm)
    ctrl = ArmController(arm=arm)
    limits = arm.limits
    target = _scaled(arm, target)
    state = sim.reset()
    qs, commands = [], []
    for _ in range(2000):  # 4 s
        cmd = ctrl.step(target, state.q, state.qdot, state.time)
        commands.append(cmd)
        state = sim.step(cmd)
        qs.append(state.q)
    qs, commands = np.array(qs), np.array(commands)
    assert np.all(qs >= limits.lower) and np.all(qs <= limits.upper)
    assert np.all(np.abs(commands) <= limits.velocity + 1e-12)
    accel = np.abs(np.diff(np.vstack([np.zeros(n), commands]), axis=0)) / PERIOD
    assert np.all(accel <= limits.acceleration * (1 + 1e-9))
    assert np.all(np.isfinite(commands))


def _limit_case(arm: Arm) -> tuple[np.ndarray, JointLimits]:
    """A target and limits under which eq. (25) pushes a joint into its stop.

    The PA-10: elbow-down toward a low target pushes S2 into its 94 degree stop (issue 4).  The other
    arms' joint ranges are too wide for a natural stop on every one (+-2 pi on the UR5 and Jaco), so
    their base joint gets a stop 0.3 rad from ``q_r`` and the target is the home point turned 0.8 rad
    about the base axis, beyond that stop.
    """
    if arm.name == "pa10":
        return np.array([0.5, 0.0, -0.5]), arm.limits
    kin = arm.kinematics()
    probe = arm.q_ref.copy()
    probe[0] += 0.1
    moved = kin.forward_kinematics(probe) - arm.shoulder
    home = arm.home_position - arm.shoulder
    turns_left = home[0] * moved[1] - home[1] * moved[0] > 0  # does +joint 0 turn the arm counter-clockwise?
    sign = 1.0 if turns_left else -1.0
    lower, upper = arm.limits.lower.copy(), arm.limits.upper.copy()
    if sign > 0:
        upper[0] = arm.q_ref[0] + 0.3
    else:
        lower[0] = arm.q_ref[0] - 0.3
    turn = 0.8
    rot = np.array([[math.cos(turn), -math.sin(turn), 0.0], [math.sin(turn), math.cos(turn), 0.0], [0.0, 0.0, 1.0]])
    limits = JointLimits(lower, upper, arm.limits.velocity.copy(), arm.limits.acceleration.copy())
    return arm.shoulder + rot @ home, limits


def test_a_joint_driven_into_its_limit_stops_at_the_margin(arm):
    """Pushed toward a stop, the joint halts before it (the PA-10's S2 at 94 degrees)."""
    target, limits = _limit_case(arm)
    sim = Simulator(arm=arm)
    ctrl = ArmController(ControllerConfig(limits=limits), arm=arm)
    state = sim.reset()
    margins = []
    for _ in range(2000):
        cmd = ctrl.step(target, state.q, state.qdot, state.time)
        state = sim.step(cmd)
        margins.append(limits.margin(state.q).min())
    closest = min(margins)
    assert closest < 0.05  # the limit was really approached: the test exercises the braking curve
    assert closest > 0.5 * ctrl.config.limit_margin  # and the arm stopped short of the stop
    stopped = int(np.argmin(limits.margin(state.q)))
    assert abs(state.qdot[stopped]) < 1e-3  # at rest against the soft limit, no chatter
    if arm.name == "pa10":
        # The whole PA-10 comes to rest; a redundant arm whose base is held may keep drifting slowly
        # in its other joints toward the nearest point it can reach.
        assert np.abs(state.qdot).max() < 1e-3


@pytest.mark.parametrize("timeout, moving", [(0.05, 0.01), (0.01, 0.1)], ids=["default-50ms", "10ms"])
def test_watchdog_brings_the_arm_to_a_smooth_stop(arm, timeout, moving):
    sim = Simulator(arm=arm)
    ctrl = ArmController(ControllerConfig(watchdog_timeout=timeout), arm=arm)
    state = sim.reset()
    start = state.end_effector.copy()
    speed = np.array([0.0, -0.15, 0.0]) * (arm.reach / get_arm("pa10").reach)  # 15 cm/s sideways on the PA-10
    k_last = 150  # targets stop after 0.3 s
    modes, commands, times, qs = [], [], [], []
    for k in range(600):
        t = state.time
        target = start + speed * t if k <= k_last else None
        qs.append(state.q)
        cmd = ctrl.step(target, state.q, state.qdot, t)
        modes.append(ctrl.mode)
        commands.append(cmd)
        times.append(t)
        state = sim.step(cmd)
    commands, times = np.array(commands), np.array(times)
    t_last = times[k_last]
    # (The period exactly at the timeout may fall either side in floating point.)
    tracking = times < t_last + timeout - 1e-9
    stopping = times > t_last + timeout + 1e-9
    assert all(m is ControllerMode.TRACKING for m, tr in zip(modes, tracking) if tr)
    assert all(m is ControllerMode.STOPPING for m, st in zip(modes, stopping) if st)
    # Moving when the watchdog fired (the arm has been settling on the last target meanwhile), then a
    # monotonic ramp down at the stop deceleration.
    first_stop = int(np.argmax([m is ControllerMode.STOPPING for m in modes]))
    speeds = np.abs(commands[first_stop - 1 :]).max(axis=1)
    # (A joint at `moving` rad/s, or the tool at half `moving` reach-lengths per second: the Panda
    # spreads the motion over seven joints and has nearly caught up with the last target by then.)
    tool_speed = np.linalg.norm(arm.kinematics().position_jacobian(qs[first_stop - 1]) @ commands[first_stop - 1])
    assert speeds[0] > moving or tool_speed > 0.5 * moving * arm.reach
    assert np.all(np.diff(speeds) <= 1e-12)
    decel = -np.diff(speeds) / PERIOD
    assert decel.max() <= ctrl.config.stop_deceleration * (1 + 1e-9)
    # All joints reach zero together (direction kept) and the arm comes to rest.
    assert np.all(commands[-1] == 0.0)
    assert np.abs(state.qdot).max() < 1e-4
    # A fresh target resumes tracking.
    ctrl.step(state.end_effector, state.q, state.qdot, state.time)
    assert ctrl.mode is ControllerMode.TRACKING


def test_watchdog_timeout_is_configurable(arm, kin):
    n = arm.n_joints
    ctrl = ArmController(ControllerConfig(watchdog_timeout=0.2), arm=arm)
    q = arm.q_ref
    z = kin.forward_kinematics(q)
    ctrl.step(z, q, np.zeros(n), 0.0)
    ctrl.step(None, q, np.zeros(n), 0.19)
    assert ctrl.mode is ControllerMode.TRACKING
    ctrl.step(None, q, np.zeros(n), 0.21)
    assert ctrl.mode is ControllerMode.STOPPING


def test_emergency_stop_latches_until_released(arm):
    sim = Simulator(arm=arm)
    ctrl = ArmController(arm=arm)
    limits = arm.limits
    state = sim.reset()
    start = state.end_effector.copy()
    speed = np.array([0.0, 0.15, 0.0]) * (arm.reach / get_arm("pa10").reach)
    commands = []
    for k in range(400):
        if k == 150:
            ctrl.emergency_stop()
        target = start + speed * state.time  # targets keep coming
        cmd = ctrl.step(target, state.q, state.qdot, state.time)
        commands.append(cmd)
        state = sim.step(cmd)
        if k >= 150:
            assert ctrl.mode is ControllerMode.EMERGENCY_STOP
    commands = np.array(commands)
    speeds = np.abs(commands[149:]).max(axis=1)
    assert speeds[0] > 0.05 and np.all(np.diff(speeds) <= 1e-12)
    assert (-np.diff(speeds) / PERIOD).max() <= limits.acceleration.max() * (1 + 1e-9)
    assert np.all(commands[-1] == 0.0)
    ctrl.release_emergency_stop()
    ctrl.step(None, state.q, state.qdot, state.time)
    assert ctrl.mode is ControllerMode.WAITING  # an old target must not restart motion
    ctrl.step(state.end_effector, state.q, state.qdot, state.time + PERIOD)
    assert ctrl.mode is ControllerMode.TRACKING


def test_waiting_for_a_first_target_holds_still(arm):
    ctrl = ArmController(arm=arm)
    q = arm.q_ref
    cmd = ctrl.step(None, q, np.zeros(arm.n_joints), 0.0)
    assert ctrl.mode is ControllerMode.WAITING and np.all(cmd == 0.0)


def test_first_command_is_acceleration_limited_from_the_measured_motion(arm, kin):
    ctrl = ArmController(arm=arm)
    limits = arm.limits
    q = arm.q_ref
    moving = np.zeros(arm.n_joints)
    moving[0] = 0.5
    cmd = ctrl.step(kin.forward_kinematics(q), q, moving, 0.0)
    assert np.all(np.abs(cmd - moving) <= limits.acceleration * PERIOD * (1 + 1e-9))


def test_a_non_finite_joint_reading_latches_the_emergency_stop(arm, kin):
    n = arm.n_joints
    ctrl = ArmController(arm=arm)
    q = arm.q_ref
    z = kin.forward_kinematics(q)
    ctrl.step(z, q, np.zeros(n), 0.0)
    broken = q.copy()
    broken[2] = np.nan
    cmd = ctrl.step(z, broken, np.zeros(n), PERIOD)
    assert ctrl.mode is ControllerMode.EMERGENCY_STOP and np.all(np.isfinite(cmd))
    ctrl.step(z, q, np.zeros(n), 2 * PERIOD)
    assert ctrl.mode is ControllerMode.EMERGENCY_STOP  # latched until released


def test_non_finite_targets_are_rejected_and_counted(arm):
    ctrl = ArmController(arm=arm)
    ctrl.step([math.nan, 0.0, 1.0], arm.q_ref, np.zeros(arm.n_joints), 0.0)
    assert ctrl.rejected_targets == 1 and ctrl.mode is ControllerMode.WAITING


def test_bad_configuration_and_inputs_name_what_was_expected(arm):
    n, d = arm.n_joints, arm.n_task
    with pytest.raises(ValueError, match="positive-definite"):
        ArmController(ControllerConfig(k1=[50.0, 50.0, -1.0] + [50.0] * (d - 3)), arm=arm)
    with pytest.raises(ValueError, match=f"{d}x{d} matrix"):
        ArmController(ControllerConfig(k2=np.eye(3)), arm=arm)
    with pytest.raises(ValueError, match="q_ref"):
        ArmController(ControllerConfig(q_ref=np.zeros(4)), arm=arm)
    with pytest.raises(ValueError, match="watchdog_timeout"):
        ArmController(ControllerConfig(watchdog_timeout=0.0), arm=arm)
    ctrl = ArmController(arm=arm)
    with pytest.raises(ValueError, match=rf"expected shape \({n},\)"):
        ctrl.step([0.5, 0.0, 1.0], np.zeros(4), np.zeros(n), 0.0)
    with pytest.raises(ValueError, match="3 coordinates"):
        ctrl.step([0.5, 0.0], np.zeros(n), np.zeros(n), 0.0)


def test_the_default_arm_is_the_pa10():
    """Code written before the registry (services, scripts) gets the paper's arm."""
    ctrl = ArmController()
    assert ctrl.arm is get_arm("pa10") and ctrl.kinematics.nq == 7
    np.testing.assert_array_equal(ctrl.config.k1, 50.0 * np.eye(4))
    np.testing.assert_array_equal(ctrl.config.k2, 5.0 * np.eye(4))
    assert ctrl.config.manipulability_threshold == 0.03 and ctrl.config.max_damping == 0.04
    assert Simulator().model.nq == 7


@pytest.mark.parametrize("feedforward", [True, False])
def test_the_no_limit_shortcut_gives_the_full_limits_numbers_bit_for_bit(arm, kin, feedforward):
    """The kernel's check of the limits' common case returns exactly what ``_limit`` returns.

    States drawn (fixed seed) across the whole joint range, near the limits too, with previous
    commands near and beyond the acceleration limit, targets near and far: the shortcut and the full
    path both occur, and every command agrees to the bit with a kernel that always calls ``_limit``.
    """
    import types

    from shared.robot.controller import _eq25_kernel

    ctrl = ArmController(ControllerConfig(feedforward=feedforward), kinematics=kin, arm=arm)
    reference = types.MethodType(_eq25_kernel(ctrl._kernel_constants, kin, fast_limits=False), ctrl)
    rng = np.random.default_rng(18)
    lim = arm.limits
    lo, hi = np.maximum(lim.lower, -2 * np.pi), np.minimum(lim.upper, 2 * np.pi)
    for k in range(400):
        span = rng.choice([0.02, 0.3, 1.0])
        q = arm.q_ref + span * rng.uniform(-1, 1, arm.n_joints) * (hi - lo) / 2
        if k % 4 == 0:
            j = rng.integers(arm.n_joints)
            q[j] = rng.choice([lo[j], hi[j]]) + rng.uniform(-0.05, 0.05)
        q = np.clip(q, lo, hi)
        ctrl.target = tuple(kin.forward_kinematics(q) + rng.normal(0, rng.choice([1e-4, 1e-2, 0.3]), 3))
        ctrl.target_velocity = tuple(rng.normal(0, 0.2, 3))
        prev = (rng.normal(0, rng.choice([1e-3, 0.1, 2.0]), arm.n_joints)).tolist()
        dt = float(rng.choice([PERIOD, 0.0017, 0.0, 4 * PERIOD]))
        fast = ctrl._track(q, q.tolist(), prev, dt)
        full = reference(q, q.tolist(), prev, dt)
        assert fast == full, f"state {k}: shortcut {fast} != full limits {full}"
    # Both paths occur: count the calls of _limit on states at rest near q_r (the shortcut) and with
    # previous commands far beyond the acceleration limit (the full path).
    calls = []
    original = ctrl._limit
    ctrl._limit = lambda cmd, ql, prev, dt: calls.append(1) or original(cmd, ql, prev, dt)
    rng = np.random.default_rng(18)
    for k in range(200):
        q = np.clip(arm.q_ref + rng.uniform(-1e-4, 1e-4, arm.n_joints), lo, hi)
        ctrl.target = tuple(kin.forward_kinematics(q) + rng.normal(0, 1e-5, 3))
        ctrl.target_velocity = (0.0, 0.0, 0.0)
        prev = rng.normal(0, 1e-4 if k % 2 else 5.0, arm.n_joints).tolist()
        ctrl._track(q, q.tolist(), prev, PERIOD)
    c = ctrl._kernel_constants
    if all(lo <= hi for lo, hi in zip(c.guard_lo, c.guard_hi)):
        assert 0 < len(calls) < 200, f"expected both paths among 200 states, _limit ran {len(calls)} times"
    else:  # braking bands that cover the whole range (the SO-101's fast joints): always the full path
        assert len(calls) == 200
