"""The paper's redundant-arm controller, eq. (25), with limits, a watchdog and an emergency stop.

The first ``d`` joints of an arm (on the paper's PA-10 ``d = 4``: S1, S2, S3, E1; each arm of
:mod:`shared.robot.arms` says its own) move the end-effector position ``Z`` toward the target ``Z_d``
with the Jacobian pseudo-inverse law of Section III-C,

.. math::

    \\dot q = K_1 J^+ (Z_d - Z) + K_2 (I_d - J^+ J)(q_r - q),  \\qquad (25)

    J^+ = J^T (J J^T + \\lambda^2 I_3)^{-1},

where ``J`` is the 3 x d position Jacobian of those joints, ``q_r`` the reference posture (elbow-down
on the PA-10) and ``K_1``, ``K_2`` positive-definite d x d gains.  Three additions make it the controller one would
run on the hardware:

* **Velocity feed-forward** ``J^+ dZ_d/dt`` (on by default): without it eq. (25) lags a moving target
  by about ``|dZ_d/dt| / K_1``; with it the lag is only what the servo and the sampling leave.
* **Damping near singularities** (Nakamura and Hanafusa, 1986): ``\\lambda = 0`` while the
  manipulability ``w = sqrt(det(J J^T))`` is at least ``w_0``; below it
  ``\\lambda^2 = \\lambda_{max}^2 (1 - w / w_0)^2``.  Away from singularities ``J^+`` is exactly the
  Moore-Penrose pseudo-inverse of the paper; at the stretched-out arm (``w = 0``) ``|J^+ x|`` stays
  below ``|x| / (2 \\lambda_{max})`` instead of growing without limit.
* **Limits**, applied in this order to all n joint velocity commands: the velocity limit (the
  whole vector is scaled, so the end-effector keeps its direction); the acceleration limit relative to
  the previous command (the change is scaled the same way); a braking curve, for joints near a
  position limit, that keeps each one slow enough to stop ``limit_margin`` short of its limit while
  decelerating at ``braking_fraction`` of its acceleration limit (such a joint may use its own full
  acceleration to get under the curve); finally no command may carry a joint past its position limit
  within one period.  Position outranks acceleration in the rare case they conflict.

The joints after the first ``d`` (the PA-10's wrist E2, W1, W2) are not part of eq. (25): a
proportional law holds them at ``q_r``.  Gains, ``q_r``, the limits and the damping settings default
to the arm's (:class:`shared.robot.arms.Arm`); the arm defaults to the PA-10.

If no target has arrived for ``watchdog_timeout`` seconds (50 ms by default) the controller ramps all
joint speeds down together at ``stop_deceleration`` and then holds still; a fresh target resumes
tracking.  :meth:`ArmController.emergency_stop` latches a stop at the full acceleration limit that only
:meth:`ArmController.release_emergency_stop` clears.

The hot path works on plain Python floats: on 3 x 4 matrices numpy's per-call overhead (about 1 us a
call) would cost more than the arithmetic.  Loops over the joints would cost as much again, so the
eq. (25) part of each step is a function written out term by term for the arm's ``d`` and ``n``,
with the controller's settings (``q_r``, gains, damping, limits) as literals:
:func:`_eq25_kernel_source` writes it (the same statements for ``d = 4, n = 7`` as a hand-unrolled
PA-10 step) and the controller compiles it at construction.  The same function checks the limits'
common case, none active, term by term, and calls :meth:`ArmController._limit` only when one may act;
both give the same numbers, bit for bit.  :func:`eq25_reference` is
the same law written plainly with numpy, used by the tests as the definition (for every arm) and by
the benchmark as the baseline.
"""

from __future__ import annotations

import enum
import math
import types
from operator import gt, lt, sub, truediv
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
import pinocchio as pin

from shared.robot.model import JointLimits, Kinematics

if TYPE_CHECKING:
    from shared.robot.arms import Arm

__all__ = [
    "ArmController",
    "ControllerConfig",
    "ControllerMode",
    "damped_pseudo_inverse",
    "damping_factor",
    "eq25_reference",
]

GainLike = float | Sequence[float] | np.ndarray


class ControllerMode(enum.Enum):
    """What the controller is doing at the current step."""

    WAITING = "waiting"  # no target received yet: hold still
    TRACKING = "tracking"  # eq. (25) toward the latest target
    STOPPING = "stopping"  # watchdog: targets stopped arriving, ramping down to rest
    EMERGENCY_STOP = "emergency_stop"  # latched stop at the acceleration limit


_WAITING = ControllerMode.WAITING
_TRACKING = ControllerMode.TRACKING
_STOPPING = ControllerMode.STOPPING
_EMERGENCY_STOP = ControllerMode.EMERGENCY_STOP


def _gain_matrix(value: GainLike, name: str, d: int) -> np.ndarray:
    """A scalar, a diagonal (d values) or a full d x d matrix, checked positive-definite."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        mat = float(arr) * np.eye(d)
    elif arr.shape == (d,):
        mat = np.diag(arr)
    elif arr.shape == (d, d):
        mat = arr.copy()
    else:
        raise ValueError(f"{name}: expected a scalar, {d} diagonal values or a {d}x{d} matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(mat)):
        raise ValueError(f"{name}: expected finite gains, got {mat.tolist()}")
    # Positive-definite means x^T K x > 0 for every x: the symmetric part's eigenvalues are positive.
    smallest = float(np.linalg.eigvalsh(0.5 * (mat + mat.T)).min())
    if smallest <= 0.0:
        raise ValueError(f"{name}: expected a positive-definite gain, got smallest eigenvalue {smallest:.3g}")
    return mat


@dataclass
class ControllerConfig:
    """Settings of :class:`ArmController` (every default documented here).

    Attributes
    ----------
    k1 : float, d values or dxd matrix, optional
        ``K_1`` of eq. (25) (1/s); the arm's by default (50/s on every registered arm).  50/s makes
        the position error decay with a 20 ms time constant, ten control periods, well inside the
        stability margin of a 500 Hz loop with servo lag.
    k2 : float, d values or dxd matrix, optional
        ``K_2`` of eq. (25) (1/s): how fast the self-motion pulls the arm toward ``q_r``; the arm's by
        default (5/s).
    q_ref : array of n, optional
        ``q_r`` (rad); the arm's reference posture by default (on the PA-10 the MJCF keyframe
        ``home``, elbow-down).  Its first d entries enter eq. (25); the others are where the
        remaining joints (the PA-10's wrist) are held.
    feedforward : bool
        Add ``J^+ dZ_d/dt``.  Uses the target velocity given to :meth:`ArmController.step`, else the
        finite difference of the last two targets (kept from the previous pair when two targets come
        less than half a period apart; the decoded positions are low-pass filtered upstream, so the
        difference does not amplify noise much).
    manipulability_threshold : float, optional
        ``w_0`` (m^3): damping starts below it; the arm's by default (0.03 on the PA-10, scaled by the
        cube of the reach on the others).  Near the PA-10's home posture (``w`` about 0.2) it is
        reached when the elbow is about 8 degrees from straight.
    max_damping : float, optional
        ``\\lambda_{max}`` (m), the damping at the singularity itself; the arm's by default (0.04 on
        the PA-10, scaled by the reach on the others).
    period : float
        Nominal control period (s): 2 ms, the paper's 500 Hz (Section III-C).  Used for the first step
        and as an upper bound (x4) on the measured step interval.
    watchdog_timeout : float
        Seconds without a new target before the smooth stop (50 ms: 25 missed targets at 500 Hz).
    stop_deceleration : float
        Deceleration (rad/s^2) of the fastest joint during a watchdog stop.
    wrist_gain : float
        Proportional gain (1/s) holding the joints outside eq. (25) (the PA-10's wrist E2, W1, W2)
        at ``q_r``.
    limit_margin : float
        Distance (rad) kept from every position limit by the braking curve.
    braking_fraction : float
        Fraction of the acceleration limit the braking curve plans with, leaving the rest to absorb
        servo lag and the discrete period.
    limits : JointLimits, optional
        Position, velocity and acceleration limits; the arm's (read from its description) by default.
    """

    k1: GainLike | None = None
    k2: GainLike | None = None
    q_ref: np.ndarray | None = None
    feedforward: bool = True
    manipulability_threshold: float | None = None
    max_damping: float | None = None
    period: float = 0.002
    watchdog_timeout: float = 0.05
    stop_deceleration: float = 2.0
    wrist_gain: float = 10.0
    limit_margin: float = math.radians(2.0)
    braking_fraction: float = 0.5
    limits: JointLimits | None = field(default=None, repr=False)

    def validated(self, arm: "Arm | str | None" = None) -> "ControllerConfig":
        """A copy with defaults filled in from ``arm`` (the PA-10 by default), raising ``ValueError``
        naming any bad setting."""
        from shared.robot.arms import get_arm

        robot = get_arm(arm)
        n, d = robot.n_joints, robot.n_task
        limits = robot.limits if self.limits is None else self.limits
        q_ref = robot.q_ref if self.q_ref is None else self.q_ref
        q_ref = np.asarray(q_ref, dtype=float)
        if q_ref.shape != (n,) or not np.all(np.isfinite(q_ref)):
            raise ValueError(f"q_ref: expected {n} finite joint angles (rad), got {q_ref.tolist()}")
        if np.any(q_ref < limits.lower) or np.any(q_ref > limits.upper):
            raise ValueError(f"q_ref: expected angles inside the joint limits, got {q_ref.tolist()}")
        for name in ("lower", "upper", "velocity", "acceleration"):
            if np.shape(getattr(limits, name)) != (n,):
                raise ValueError(f"limits.{name}: expected {n} values, got shape {np.shape(getattr(limits, name))}")
        threshold = robot.manipulability_threshold if self.manipulability_threshold is None else self.manipulability_threshold
        damping = robot.max_damping if self.max_damping is None else self.max_damping
        positive = {
            "manipulability_threshold": threshold,
            "max_damping": damping,
            "period": self.period,
            "watchdog_timeout": self.watchdog_timeout,
            "stop_deceleration": self.stop_deceleration,
            "wrist_gain": self.wrist_gain,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a positive number, got {value!r}")
        if not (0.0 <= self.limit_margin < 0.5):
            raise ValueError(f"limit_margin: expected 0 <= margin < 0.5 rad, got {self.limit_margin!r}")
        if not (0.0 < self.braking_fraction <= 1.0):
            raise ValueError(f"braking_fraction: expected a number in (0, 1], got {self.braking_fraction!r}")
        return ControllerConfig(
            k1=_gain_matrix(robot.spec.k1 if self.k1 is None else self.k1, "k1", d),
            k2=_gain_matrix(robot.spec.k2 if self.k2 is None else self.k2, "k2", d),
            q_ref=q_ref.copy(),
            feedforward=bool(self.feedforward),
            manipulability_threshold=float(threshold),
            max_damping=float(damping),
            period=float(self.period),
            watchdog_timeout=float(self.watchdog_timeout),
            stop_deceleration=float(self.stop_deceleration),
            wrist_gain=float(self.wrist_gain),
            limit_margin=float(self.limit_margin),
            braking_fraction=float(self.braking_fraction),
            limits=limits,
        )


def damping_factor(manipulability: float, threshold: float, max_damping: float) -> float:
    """``\\lambda^2`` of the damped pseudo-inverse for a manipulability ``w`` (see the module notes)."""
    if manipulability >= threshold:
        return 0.0
    ratio = 1.0 - manipulability / threshold
    return max_damping * max_damping * ratio * ratio


def damped_pseudo_inverse(jac: np.ndarray, threshold: float = 0.03, max_damping: float = 0.04) -> np.ndarray:
    """``J^+ = J^T (J J^T + \\lambda^2 I)^{-1}`` of eq. (25) with the damping of :func:`damping_factor`.

    Parameters
    ----------
    jac : numpy.ndarray, shape (3, d)
        Position Jacobian of the task joints.
    threshold, max_damping : float
        ``w_0`` and ``\\lambda_{max}``.

    Returns
    -------
    numpy.ndarray, shape (d, 3)
    """
    jac = np.asarray(jac, dtype=float)
    jjt = jac @ jac.T
    w = math.sqrt(max(float(np.linalg.det(jjt)), 0.0))
    lam2 = damping_factor(w, threshold, max_damping)
    return jac.T @ np.linalg.inv(jjt + lam2 * np.eye(jac.shape[0]))


def eq25_reference(
    jac: np.ndarray,
    position: np.ndarray,
    target: np.ndarray,
    q: np.ndarray,
    q_ref: np.ndarray,
    k1: np.ndarray,
    k2: np.ndarray,
    target_velocity: np.ndarray | None = None,
    threshold: float = 0.03,
    max_damping: float = 0.04,
) -> np.ndarray:
    """Eq. (25) written plainly with numpy, for the first ``d`` joints (no limits).

    ``qdot = K1 J+ (Zd - Z) + J+ dZd/dt + K2 (I - J+ J)(q_r - q)``; the feed-forward term is left out
    when ``target_velocity`` is None.  This is the definition the fast :class:`ArmController` is tested
    against, and the naive baseline of the benchmark.
    """
    d = jac.shape[1]
    jpinv = damped_pseudo_inverse(jac, threshold, max_damping)
    qdot = k1 @ (jpinv @ (np.asarray(target) - np.asarray(position)))
    if target_velocity is not None:
        qdot = qdot + jpinv @ np.asarray(target_velocity)
    qdot = qdot + k2 @ ((np.eye(d) - jpinv @ jac) @ (np.asarray(q_ref)[:d] - np.asarray(q)[:d]))
    return qdot


def _names(prefix: str, count: int) -> list[str]:
    return [f"{prefix}{i}" for i in range(count)]


def _tuple(names: Sequence[str]) -> str:
    return ", ".join(names) + ("," if len(names) == 1 else "")


def _dot(x: Sequence[str], y: Sequence[str]) -> str:
    return " + ".join(f"{a} * {b}" for a, b in zip(x, y))


def _lit(x: float) -> str:
    """``x`` as a Python literal that reads back bit for bit (infinite limits by name)."""
    x = float(x)
    if math.isinf(x):
        return "_INF" if x > 0 else "-_INF"
    if not math.isfinite(x):
        raise ValueError(f"eq. (25) kernel: expected a finite constant or an infinite limit, got {x!r}")
    return repr(x)


@dataclass(frozen=True)
class _KernelConstants:
    """What one controller's step holds fixed, written into its kernel as literals."""

    d: int
    n: int
    q_ref: tuple[float, ...]
    w0: float
    lam2_max: float
    k1: float | None  # None: a full K1 matrix (the general branch)
    k2: float | None
    wrist_gain: float
    feedforward: bool
    vmax: tuple[float, ...]
    amax: tuple[float, ...]
    guard_lo: tuple[float, ...]
    guard_hi: tuple[float, ...]


def _eq25_kernel_source(c: _KernelConstants, fast_limits: bool = True) -> str:
    """Source of ``_track(self, q, ql, prev, dt)``: eq. (25) written out for ``d`` task joints of ``n``.

    Every product of the 3 x d Jacobian appears as its own term and every constant of the controller
    (``q_r``, gains, damping schedule, limits) as a literal, so a step runs no loop, no attribute
    lookup of a setting and no numpy call beyond Pinocchio's Jacobian.  The limits' common case, no
    limit active (every command within its velocity limit, every change within ``a_max dt``, every
    joint outside its braking band), is checked term by term and returns the commands as they are:
    exactly what :meth:`ArmController._limit` returns then.  Otherwise ``_limit`` applies them.
    ``fast_limits=False`` leaves that check out (every step through ``_limit``: the tests' reference).
    """
    d, n = c.d, c.n
    if not 3 <= d <= n:
        raise ValueError(f"eq. (25) kernel: expected 3 <= d <= n, got d={d}, n={n}")
    for name in ("q_ref", "vmax", "amax", "guard_lo", "guard_hi"):
        if len(getattr(c, name)) != n:
            raise ValueError(f"eq. (25) kernel: expected {n} values of {name}, got {len(getattr(c, name))}")
    scalar = c.k1 is not None and c.k2 is not None
    rows = [[f"a{r}_{i}" for i in range(d)] for r in range(3)]
    q, res, out, old = _names("q", n), _names("r", d), _names("c", n), _names("p", n)
    spare = ["_"] * (n - d)
    held = [f"{_lit(c.wrist_gain)} * ({_lit(c.q_ref[j])} - {q[j]})" for j in range(d, n)]
    ff = c.feedforward
    lines = [
        "def _track(self, q, ql, prev, dt):",
        "    jac = _jacobian(_model, _data, q, _frame, _lwa)",
        "    # computeFrameJacobian(q) has just refreshed the frame placement: Z(q) comes for free.",
        "    zx, zy, zz = _z.tolist()",
        "    j0, j1, j2 = jac[:3].tolist()",
        "    tx, ty, tz = self.target",
        "    ex, ey, ez = tx - zx, ty - zy, tz - zz",
        "    self.error = (ex, ey, ez)",
        f"    {_tuple(rows[0] + spare)} = j0",
        f"    {_tuple(rows[1] + spare)} = j1",
        f"    {_tuple(rows[2] + spare)} = j2",
        "    # A = J J^T (symmetric 3 x 3)",
        f"    s00 = {_dot(rows[0], rows[0])}",
        f"    s01 = {_dot(rows[0], rows[1])}",
        f"    s02 = {_dot(rows[0], rows[2])}",
        f"    s11 = {_dot(rows[1], rows[1])}",
        f"    s12 = {_dot(rows[1], rows[2])}",
        f"    s22 = {_dot(rows[2], rows[2])}",
        "    # Cofactors; det(J J^T) = w^2 gives the manipulability for the damping schedule.",
        "    c00 = s11 * s22 - s12 * s12",
        "    c01 = s02 * s12 - s01 * s22",
        "    c02 = s01 * s12 - s02 * s11",
        "    det = s00 * c00 + s01 * c01 + s02 * c02",
        "    w = math.sqrt(det) if det > 0.0 else 0.0",
        "    self.manipulability = w",
        "    lam2 = 0.0",
        f"    if w < {_lit(c.w0)}:",
        f"        ratio = 1.0 - w / {_lit(c.w0)}",
        f"        lam2 = {_lit(c.lam2_max)} * ratio * ratio",
        "        s00 += lam2",
        "        s11 += lam2",
        "        s22 += lam2",
        "        c00 = s11 * s22 - s12 * s12",
        "        c01 = s02 * s12 - s01 * s22",
        "        c02 = s01 * s12 - s02 * s11",
        "        det = s00 * c00 + s01 * c01 + s02 * c02",
        "    self.damping = lam2",
        "    inv_det = 1.0 / det if det > 0.0 else 0.0  # det > 0 whenever lambda > 0 or w > 0",
        "    # B = (J J^T + lambda^2 I)^-1 from the cofactors, symmetric; J+ x = J^T (B x).",
        "    b00, b01, b02 = c00 * inv_det, c01 * inv_det, c02 * inv_det",
        "    b11 = (s00 * s22 - s02 * s02) * inv_det",
        "    b12 = (s01 * s02 - s00 * s12) * inv_det",
        "    b22 = (s00 * s11 - s01 * s01) * inv_det",
        f"    {_tuple(q)} = ql",
        f"    {_tuple(res)} = {', '.join(f'{_lit(c.q_ref[i])} - {q[i]}' for i in range(d))}",
        "    # s = J r, the task-space image of the posture error (for the null-space projector).",
        f"    sx = {_dot(rows[0], res)}",
        f"    sy = {_dot(rows[1], res)}",
        f"    sz = {_dot(rows[2], res)}",
        "    vx, vy, vz = self.target_velocity" if ff else "    vx = vy = vz = 0.0",
    ]
    if scalar:
        k1, k2 = _lit(c.k1), _lit(c.k2)  # type: ignore[arg-type]
        lines += [
            "    # Scalar gains: K1 J+ e + J+ v + k2 (r - J+ J r) = J^T B (k1 e + v - k2 J r) + k2 r.",
            f"    ux = {k1} * ex + vx - {k2} * sx",
            f"    uy = {k1} * ey + vy - {k2} * sy",
            f"    uz = {k1} * ez + vz - {k2} * sz",
            "    yx = b00 * ux + b01 * uy + b02 * uz",
            "    yy = b01 * ux + b11 * uy + b12 * uz",
            "    yz = b02 * ux + b12 * uy + b22 * uz",
        ]
        lines += [f"    {out[i]} = {rows[0][i]} * yx + {rows[1][i]} * yy + {rows[2][i]} * yz + {k2} * {res[i]}"
                  for i in range(d)]
    else:
        lines += [
            "    # General positive-definite K1, K2: the three J+ products separately.",
            f"    {_tuple(out[:d])} = self._task_general(({_tuple(rows[0])}), ({_tuple(rows[1])}), ({_tuple(rows[2])}),",
            "        (b00, b01, b02, b11, b12, b22), (ex, ey, ez), (vx, vy, vz), (sx, sy, sz),",
            f"        ({_tuple(res)}))",
        ]
    lines += [f"    {out[j]} = {held[j - d]}" for j in range(d, n)]
    # No limit active: the checks of _limit's four stages, each the condition under which it leaves
    # the commands as they are (comparisons are False for NaN, which then takes the full path).
    steps = {a: f"da{k}" for k, a in enumerate(dict.fromkeys(c.amax))}
    checks = [f"-{_lit(c.vmax[i])} <= {out[i]} <= {_lit(c.vmax[i])}" for i in range(n)]
    checks += [f"-{steps[c.amax[i]]} <= {out[i]} - {old[i]} <= {steps[c.amax[i]]}" for i in range(n)]
    checks += [f"{_lit(c.guard_lo[i])} <= {q[i]} <= {_lit(c.guard_hi[i])}" for i in range(n)]
    # An arm whose braking bands cover its whole range (the SO-101: 10 rad/s joints) always brakes.
    if fast_limits and all(lo <= hi for lo, hi in zip(c.guard_lo, c.guard_hi)):
        lines += [
        "    if dt > 0.0:",
        f"        {_tuple(old)} = prev",
        *[f"        {name} = {_lit(a)} * dt" for a, name in steps.items()],
        "        if (" + "\n                and ".join(checks) + "):",
        f"            return [{', '.join(out)}]",
        ]
    lines.append(f"    return self._limit([{', '.join(out)}], ql, prev, dt)")
    return "\n".join(lines) + "\n"


def _eq25_kernel(c: _KernelConstants, kinematics: Kinematics, fast_limits: bool = True) -> Callable[..., list[float]]:
    """The compiled :func:`_eq25_kernel_source` of one controller, bound to its Pinocchio model."""
    placement = kinematics.data.oMf[kinematics.frame_id]  # kept here: _z below is a view into it
    namespace: dict[str, object] = {
        "math": math,
        "_INF": math.inf,
        "_jacobian": pin.computeFrameJacobian,
        "_model": kinematics.model,
        "_data": kinematics.data,
        "_frame": kinematics.frame_id,
        "_lwa": pin.ReferenceFrame.LOCAL_WORLD_ALIGNED,
        # A view into data.oMf[frame].translation, refreshed in place by every computeFrameJacobian;
        # reading it costs a tenth of indexing data.oMf each step.
        "_placement": placement,
        "_z": placement.translation,
    }
    exec(compile(_eq25_kernel_source(c, fast_limits), f"<eq. (25) step, d={c.d}, n={c.n}>", "exec"), namespace)
    return namespace["_track"]  # type: ignore[return-value]


class ArmController:
    """Eq. (25) on an arm's first ``d`` joints (the PA-10's four by default), one period per :meth:`step`.

    Parameters
    ----------
    config : ControllerConfig, optional
        Gains, limits and timing; the documented defaults (the arm's) otherwise.
    kinematics : Kinematics, optional
        Pinocchio model and work area; a fresh one of the arm's description by default.
    arm : Arm or str, optional
        The registered arm (:func:`shared.robot.arms.get_arm`); the PA-10 by default.

    Notes
    -----
    State (all explicit attributes, no I/O): the latest target, its time and velocity, the previous
    command and step time, the mode, and diagnostics of the last step (``error``, ``manipulability``,
    ``damping``).  Not thread-safe: one controller per control loop.
    """

    def __init__(
        self,
        config: ControllerConfig | None = None,
        kinematics: Kinematics | None = None,
        *,
        arm: "Arm | str | None" = None,
    ) -> None:
        from shared.robot.arms import get_arm

        self.arm = get_arm(arm)
        self.config = (config or ControllerConfig()).validated(self.arm)
        self.kinematics = kinematics or self.arm.kinematics()
        cfg = self.config
        assert cfg.limits is not None and cfg.q_ref is not None  # filled by validated()
        self._n = n = self.arm.n_joints
        self._d = d = self.arm.n_task
        if self.kinematics.nq != n:
            raise ValueError(f"kinematics: expected a model of {n} joints for arm {self.arm.name}, got {self.kinematics.nq}")
        k1 = np.asarray(cfg.k1)
        k2 = np.asarray(cfg.k2)
        # Scalar gains (a multiple of I) allow the cheapest form of eq. (25), see _task_velocity.
        self._k1_scalar = float(k1[0, 0]) if np.array_equal(k1, k1[0, 0] * np.eye(d)) else None
        self._k2_scalar = float(k2[0, 0]) if np.array_equal(k2, k2[0, 0] * np.eye(d)) else None
        self._k1 = tuple(tuple(float(x) for x in row) for row in k1)
        self._k2 = tuple(tuple(float(x) for x in row) for row in k2)
        self._q_ref = tuple(float(x) for x in cfg.q_ref)
        lim = cfg.limits
        margin = cfg.limit_margin
        self._hard_lo = tuple(float(x) for x in lim.lower)
        self._hard_hi = tuple(float(x) for x in lim.upper)
        self._soft_lo = tuple(float(x) + margin for x in lim.lower)
        self._soft_hi = tuple(float(x) - margin for x in lim.upper)
        self._vmax = tuple(float(x) for x in lim.velocity)
        self._amax = tuple(float(x) for x in lim.acceleration)
        self._brake = tuple(2.0 * cfg.braking_fraction * float(x) for x in lim.acceleration)
        # Joints farther than a full-speed stop (v^2 / brake) from a soft limit need no braking curve;
        # joints farther than one period at full speed from a hard limit cannot cross it.
        self._guard_hi = tuple(h - v * v / b for h, v, b in zip(self._soft_hi, self._vmax, self._brake))
        self._guard_lo = tuple(lo + v * v / b for lo, v, b in zip(self._soft_lo, self._vmax, self._brake))
        self._hard_guard_hi = tuple(h - 1.01 * v * 4.0 * cfg.period for h, v in zip(self._hard_hi, self._vmax))
        self._hard_guard_lo = tuple(lo + 1.01 * v * 4.0 * cfg.period for lo, v in zip(self._hard_lo, self._vmax))
        self._period = cfg.period
        self._vmax_uniform = self._vmax[0] if len(set(self._vmax)) == 1 else None
        self._amax_uniform = self._amax[0] if len(set(self._amax)) == 1 else None
        self._vmax_min = min(self._vmax)
        self._amax_min = min(self._amax)
        self._amax_dt = tuple(a * cfg.period for a in self._amax)
        self._feedforward = cfg.feedforward
        self._wrist_gain = cfg.wrist_gain
        self._watchdog = cfg.watchdog_timeout
        self._min_fd_interval = 0.5 * cfg.period
        self._w0 = cfg.manipulability_threshold
        self._lam2_max = cfg.max_damping * cfg.max_damping
        self._max_dt = 4.0 * cfg.period
        # The eq. (25) part of a step, written out for this arm's d and n (see the module notes).
        self._kernel_constants = _KernelConstants(
            d=d, n=n, q_ref=self._q_ref, w0=self._w0, lam2_max=self._lam2_max, k1=self._k1_scalar,
            k2=self._k2_scalar, wrist_gain=self._wrist_gain, feedforward=self._feedforward, vmax=self._vmax,
            amax=self._amax, guard_lo=self._guard_lo, guard_hi=self._guard_hi)
        self._track = types.MethodType(_eq25_kernel(self._kernel_constants, self.kinematics), self)
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget targets and motion: the next step starts from rest in :attr:`ControllerMode.WAITING`."""
        self.mode = ControllerMode.WAITING
        self.target: tuple[float, float, float] | None = None
        self.target_time: float | None = None
        self.target_velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.previous_command: list[float] | None = None
        self.previous_time: float | None = None
        self.estop_latched = False
        self.rejected_targets = 0
        #: Diagnostics of the last step: Z_d - Z (m), manipulability w (m^3), lambda^2 (m^2).
        self.error: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self.manipulability = float("nan")
        self.damping = 0.0

    def emergency_stop(self) -> None:
        """Latch an emergency stop: from the next step, decelerate at the acceleration limit to rest."""
        self.estop_latched = True

    def release_emergency_stop(self) -> None:
        """Clear a latched emergency stop; tracking resumes with the next fresh target."""
        self.estop_latched = False
        self.target_time = None  # an old target must not restart motion
        self.mode = ControllerMode.WAITING

    # ------------------------------------------------------------------ step
    def step(
        self,
        target: Sequence[float] | np.ndarray | None,
        q: np.ndarray,
        qdot: np.ndarray,
        t: float,
        target_velocity: Sequence[float] | np.ndarray | None = None,
    ) -> np.ndarray:
        """One control period: joint velocity commands for the measured state.

        Parameters
        ----------
        target : array of 3 or None
            New desired end-effector position ``Z_d`` (m, base frame), or None when no new target
            arrived this period (the last one is kept until the watchdog fires).  Non-finite targets
            are counted in :attr:`rejected_targets` and treated as missing.
        q : numpy.ndarray, shape (n,)
            Measured joint positions (rad); a non-finite value latches the emergency stop.
        qdot : numpy.ndarray, shape (n,)
            Measured joint velocities (rad/s); they seed the acceleration limit on the first step.
        t : float
            Time of the measurement (s), monotonic.
        target_velocity : array of 3, optional
            ``dZ_d/dt`` (m/s) for the feed-forward; estimated from consecutive targets when omitted.

        Returns
        -------
        numpy.ndarray, shape (n,)
            Joint velocity commands (rad/s) within every limit.
        """
        if type(q) is not np.ndarray or q.dtype != np.float64:
            q = np.asarray(q, dtype=float)
        if q.shape != (self._n,):
            raise ValueError(f"joint positions: expected shape ({self._n},), got {q.shape}")
        ql = q.tolist()
        if not math.isfinite(sum(ql)):
            # A joint reading that is not a number means a sensor or bus fault: stop, and stay stopped.
            self.estop_latched = True
        t = float(t)
        if self.previous_time is None:
            dt = self.config.period
        else:
            dt = t - self.previous_time
            dt = 0.0 if dt < 0.0 else (self._max_dt if dt > self._max_dt else dt)
        prev = self.previous_command
        if prev is None:
            qd_meas = np.asarray(qdot, dtype=float).tolist()
            if len(qd_meas) != self._n:
                raise ValueError(f"joint velocities: expected {self._n} values, got {len(qd_meas)}")
            # Seed from the measured motion (within the velocity limit) so the first command is
            # acceleration-limited relative to what the arm is really doing.
            prev = [max(-vm, min(vm, v)) if math.isfinite(v) else 0.0 for v, vm in zip(qd_meas, self._vmax)]

        if target is not None:
            self._accept_target(target, t, target_velocity)

        if self.estop_latched:
            self.mode = _EMERGENCY_STOP
            cmd = self._ramp_down(prev, dt, None)
        elif self.target_time is None:
            self.mode = _WAITING
            cmd = self._ramp_down(prev, dt, self.config.stop_deceleration)
        elif t - self.target_time > self._watchdog:
            self.mode = _STOPPING
            cmd = self._ramp_down(prev, dt, self.config.stop_deceleration)
        else:
            self.mode = _TRACKING
            cmd = self._track(q, ql, prev, dt)

        self.previous_command = cmd
        self.previous_time = t
        return np.array(cmd)

    # ------------------------------------------------------------------ internals
    def _accept_target(self, target: Sequence[float] | np.ndarray, t: float, velocity: Sequence[float] | np.ndarray | None) -> None:
        values = target.tolist() if type(target) is np.ndarray else [float(v) for v in target]
        if len(values) != 3:
            raise ValueError(f"target: expected 3 coordinates (m), got {len(values)}")
        x, y, z = values
        if not math.isfinite(x + y + z):  # the sum is finite only if every coordinate is
            self.rejected_targets += 1
            return
        if velocity is not None:
            vel = velocity.tolist() if type(velocity) is np.ndarray else [float(v) for v in velocity]
            if len(vel) != 3:
                raise ValueError(f"target_velocity: expected 3 values (m/s), got {len(vel)}")
            self.target_velocity = tuple(vel) if math.isfinite(vel[0] + vel[1] + vel[2]) else (0.0, 0.0, 0.0)
        elif self.target_time is not None:
            interval = t - self.target_time
            if interval > self._watchdog:
                self.target_velocity = (0.0, 0.0, 0.0)  # a new stream: no history to difference
            elif interval >= self._min_fd_interval:
                inv = 1.0 / interval
                px, py, pz = self.target  # type: ignore[misc]
                self.target_velocity = ((x - px) * inv, (y - py) * inv, (z - pz) * inv)
            # else: two targets within half a period (bunched delivery): keep the last estimate
            # rather than divide a small step by a tiny interval.
        else:
            self.target_velocity = (0.0, 0.0, 0.0)
        self.target = (x, y, z)
        self.target_time = t

    def _task_general(
        self,
        a0: tuple[float, ...],
        a1: tuple[float, ...],
        a2: tuple[float, ...],
        b: tuple[float, float, float, float, float, float],
        e: tuple[float, float, float],
        v: tuple[float, float, float],
        s: tuple[float, float, float],
        r: tuple[float, ...],
    ) -> list[float]:
        """Eq. (25) for general positive-definite ``K1``, ``K2``: ``K1 J+ e + J+ v + K2 (r - J+ J r)``.

        ``a0..a2`` are the Jacobian's rows (task joints), ``b`` the upper triangle of
        ``(J J^T + lambda^2 I)^-1``, ``s = J r``.  Off the hot path: services use scalar gains.
        """
        b00, b01, b02, b11, b12, b22 = b

        def jpinv(px: float, py: float, pz: float) -> list[float]:
            hx = b00 * px + b01 * py + b02 * pz
            hy = b01 * px + b11 * py + b12 * pz
            hz = b02 * px + b12 * py + b22 * pz
            return [x * hx + y * hy + z * hz for x, y, z in zip(a0, a1, a2)]

        g = jpinv(*e)
        f = jpinv(*v)
        p = jpinv(*s)
        t1 = [sum(k * x for k, x in zip(row, g)) for row in self._k1]
        rest = [ri - pi for ri, pi in zip(r, p)]
        t2 = [sum(k * x for k, x in zip(row, rest)) for row in self._k2]
        return [x + y + z for x, y, z in zip(t1, f, t2)]

    def _limit(self, cmd: list[float], ql: list[float], prev: list[float], dt: float) -> list[float]:
        """The limits of the module notes, in their order, on one step's commands."""
        # ---- limits (order and reasons in the module notes)
        # 1. Velocity limit, scaling the whole vector so the end-effector keeps its direction.  The
        #    largest |command| against the smallest limit first (max/min beat a map): only when that
        #    exceeds 1 do unequal per-joint limits need the exact ratio.
        top, bottom = max(cmd), min(cmd)
        peak = (top if top > -bottom else -bottom) / self._vmax_min
        if peak > 1.0 and self._vmax_uniform is None:
            peak = max(map(truediv, map(abs, cmd), self._vmax))
        if peak > 1.0:
            inv = 1.0 / peak
            cmd = [c * inv for c in cmd]
        # 2. Acceleration limit relative to the previous command, scaling the change (same shortcut).
        if dt > 0.0:
            delta = list(map(sub, cmd, prev))
            top, bottom = max(delta), min(delta)
            peak = (top if top > -bottom else -bottom) / (self._amax_min * dt)
            if peak > 1.0 and self._amax_uniform is None:
                allowed = self._amax_dt if dt == self._period else [a * dt for a in self._amax]
                peak = max(map(truediv, map(abs, delta), allowed))
            if peak > 1.0:
                inv = 1.0 / peak
                cmd = [p + d * inv for p, d in zip(prev, delta)]
        else:
            cmd = list(prev)
        # 3. Braking curve, only for joints closer to a limit than a full-speed stop needs: never
        #    faster toward the limit than allows stopping at limit - margin.  Such a joint may use its
        #    own full acceleration to get under the curve, whatever the scaling above allowed it.
        if any(map(gt, ql, self._guard_hi)) or any(map(lt, ql, self._guard_lo)):
            self._brake_toward_limits(cmd, ql, prev, dt)
            # 4. Hard bound: no command carries a joint past its limit within one period.  Commands
            #    are within the velocity limit, so only joints within v_max * dt of a limit (inside the
            #    braking band) need the check.
            if dt > 0.0 and (any(map(gt, ql, self._hard_guard_hi)) or any(map(lt, ql, self._hard_guard_lo))):
                self._stay_inside(cmd, ql, dt)
        return cmd

    def _brake_toward_limits(self, cmd: list[float], ql: list[float], prev: list[float], dt: float) -> None:
        """Cap each joint's speed toward its soft limit at ``sqrt(2 a_brake room)`` (in place).

        A joint above its curve slows toward it by at most its acceleration limit per period; since
        the curve itself asks only ``a_brake`` (a fraction of that), the joint catches it up.
        """
        soft_hi, soft_lo, brake, amax = self._soft_hi, self._soft_lo, self._brake, self._amax
        for i in range(self._n):
            c = cmd[i]
            # Toward the upper limit: over the curve when c > sqrt(brake room), i.e. c^2 > brake room
            # (no square root for the joints under it); toward the lower limit alike.
            if c > 0.0:
                room = soft_hi[i] - ql[i]
                if room <= 0.0 or c * c > brake[i] * room:
                    up = math.sqrt(brake[i] * room) if room > 0.0 else 0.0
                    floor = prev[i] - amax[i] * dt
                    cmd[i] = up if up > floor else floor
            elif c < 0.0:
                room = ql[i] - soft_lo[i]
                if room <= 0.0 or c * c > brake[i] * room:
                    down = -math.sqrt(brake[i] * room) if room > 0.0 else 0.0
                    ceiling = prev[i] + amax[i] * dt
                    cmd[i] = down if down < ceiling else ceiling

    def _stay_inside(self, cmd: list[float], ql: list[float], dt: float) -> None:
        """Cap each joint's command so ``q + cmd dt`` stays within the hard limits (in place)."""
        inv_dt = 1.0 / dt
        for i in range(self._n):
            up = (self._hard_hi[i] - ql[i]) * inv_dt
            down = (self._hard_lo[i] - ql[i]) * inv_dt
            if up < 0.0:
                up = 0.0
            if down > 0.0:
                down = 0.0
            c = cmd[i]
            cmd[i] = up if c > up else (down if c < down else c)

    def _accelerate(self, prev: list[float], cmd: list[float], dt: float, deceleration: float | None) -> list[float]:
        """Move from ``prev`` toward ``cmd``, each joint's change at most ``a dt`` (scaled together).

        ``a`` is the acceleration limit, or ``deceleration`` (capped by it) for a watchdog stop.
        """
        if dt == self._period and deceleration is None:
            allowed = self._amax_dt
        else:
            rate = self._amax if deceleration is None else [min(a, deceleration) for a in self._amax]
            allowed = [a * dt for a in rate]
        delta = list(map(sub, cmd, prev))
        if dt <= 0.0:
            return list(prev)
        if allowed is self._amax_dt and self._amax_uniform is not None:
            top, bottom = max(delta), min(delta)
            peak = (top if top > -bottom else -bottom) / self._amax_dt[0]
        else:
            peak = max(map(truediv, map(abs, delta), allowed))
        if peak <= 1.0:
            return cmd
        inv = 1.0 / peak
        return [p + d * inv for p, d in zip(prev, delta)]

    def _ramp_down(self, prev: list[float], dt: float, deceleration: float | None) -> list[float]:
        """Toward rest along the current direction of motion, at ``deceleration`` (None: a_max)."""
        return self._accelerate(prev, [0.0] * self._n, dt, deceleration)
