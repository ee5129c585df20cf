"""Human-to-robot workspace map: decoded positions in the shoulder frame become robot targets.

The decoder reconstructs the position ``Z`` the user attends to in the frame of their right shoulder
(metres; x is depth, away from the body, as in the paper's Fig. 1b; y to the left; z up).  The robot
is bigger than the arm it replicates, so, as in Section III-C ("each coordinate Z_i was scaled up
according to the difference of the length of the human arm and the robotic manipulator"), the map is

.. math::

    Z_d = \\mathrm{clip}(s \\, Z + o), \\qquad s = L_{robot} / L_{human},

with ``o`` a configurable offset (the robot-frame point the human shoulder maps to) and ``clip`` the
configurable bounds: first a box, then a spherical shell around the robot's shoulder (joint S2) with
radii ``r_min`` and ``r_max``, which keeps every target inside the arm's reach and away from both the
stretched-out singularity and the base.

Defaults (all in :class:`WorkspaceMap`): ``L_human`` = 0.676 m, the shoulder-to-hand-centre length
of a 1.75 m adult from Winter's anthropometric segment fractions (upper arm 0.186 H, forearm
0.146 H, half the hand 0.054 H); ``L_robot`` = 1.0 m, shoulder to tool of the PA-10 from the MJCF;
the offset that sends a relaxed hand in front of the body, ``(0.35, 0, -0.20)`` m from the shoulder,
to the tool position of the robot's elbow-down home posture; a box around that point (x 0.40-0.76,
y +-0.30, z 0.87-1.12 m) inside which the elbow-down posture exists within the joint limits, and a
shell of 0.60-0.95 of the reach.  On this floor-mounted arm, elbow-down targets lower than about
0.86 m would need S2 past its 94 degree stop; the tests check that every bounded target is reached.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np

from shared.robot.model import Kinematics, load_home_configuration

__all__ = [
    "DEFAULT_HUMAN_ARM_LENGTH",
    "NOMINAL_HAND_POSITION",
    "WorkspaceMap",
]

#: Shoulder to hand centre (m): (0.186 + 0.146 + 0.108 / 2) x 1.75 m (Winter's segment fractions).
DEFAULT_HUMAN_ARM_LENGTH = (0.186 + 0.146 + 0.108 / 2.0) * 1.75
#: A relaxed hand in front of the body, in the shoulder frame (m); maps to the robot's home tool point.
NOMINAL_HAND_POSITION = (0.35, 0.0, -0.20)
# Box around the home tool point (m, robot base frame), as (lower, upper) offsets from it.
_BOX_BELOW = (-0.21, -0.30, -0.12)
_BOX_ABOVE = (0.15, 0.30, 0.13)


def _vec3(value: object, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected 3 finite numbers (m), got {np.asarray(value).tolist()}")
    return arr


@dataclass(frozen=True)
class WorkspaceMap:
    """Scale, offset and bounds from the human shoulder frame to robot end-effector targets.

    Attributes
    ----------
    scale : float
        ``s = L_robot / L_human``.
    offset : numpy.ndarray, shape (3,)
        Robot-frame point (m) the human shoulder origin maps to.
    lower, upper : numpy.ndarray, shape (3,)
        Box bounds (m, robot base frame).
    shoulder : numpy.ndarray, shape (3,)
        Centre of the reach shell: the robot's shoulder (joint S2) (m).
    min_radius, max_radius : float
        Radii (m) of the reach shell around ``shoulder``.
    """

    scale: float
    offset: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    shoulder: np.ndarray
    min_radius: float
    max_radius: float

    def __post_init__(self) -> None:
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale: expected a positive number, got {self.scale!r}")
        for name in ("offset", "lower", "upper", "shoulder"):
            object.__setattr__(self, name, _vec3(getattr(self, name), name))
        if np.any(self.lower >= self.upper):
            raise ValueError(
                f"bounds: expected lower < upper on every axis, got lower {self.lower.tolist()} "
                f"upper {self.upper.tolist()}"
            )
        if not (0.0 <= self.min_radius < self.max_radius):
            raise ValueError(
                f"reach shell: expected 0 <= min_radius < max_radius, got {self.min_radius!r}, {self.max_radius!r}"
            )
        # Plain-float copies for to_robot_point.
        object.__setattr__(self, "_offset", tuple(self.offset.tolist()))
        object.__setattr__(self, "_bounds", (tuple(self.lower.tolist()), tuple(self.upper.tolist()),
                                             tuple(self.shoulder.tolist())))

    @classmethod
    def from_arm_lengths(
        cls,
        human_arm_length: float = DEFAULT_HUMAN_ARM_LENGTH,
        robot_arm_length: float | None = None,
        offset: np.ndarray | None = None,
        lower: np.ndarray | None = None,
        upper: np.ndarray | None = None,
        min_radius_fraction: float = 0.60,
        max_radius_fraction: float = 0.95,
        kinematics: Kinematics | None = None,
    ) -> "WorkspaceMap":
        """The map of Section III-C from arm lengths; every unset value gets the module's default.

        Parameters
        ----------
        human_arm_length : float
            Shoulder to hand (m) of the user.
        robot_arm_length : float, optional
            Shoulder (S2) to tool (m) of the robot at the stretched-out posture; from the MJCF.
        offset : array of 3, optional
            Where the human shoulder maps to (m); by default the point that sends
            :data:`NOMINAL_HAND_POSITION` to the tool position at the home posture.
        lower, upper : array of 3, optional
            Box bounds (m); by default a box around the home tool position where the elbow-down
            posture exists within the joint limits.
        min_radius_fraction, max_radius_fraction : float
            Reach shell radii as fractions of ``robot_arm_length``.
        kinematics : Kinematics, optional
            Pinocchio kinematics of the robot (to measure the arm and the home posture).
        """
        if not (np.isfinite(human_arm_length) and human_arm_length > 0):
            raise ValueError(f"human_arm_length: expected a positive length (m), got {human_arm_length!r}")
        kin = kinematics or Kinematics()
        straight = kin.joint_positions(np.zeros(kin.nq))
        shoulder = straight[1]
        if robot_arm_length is None:
            robot_arm_length = float(np.linalg.norm(kin.forward_kinematics(np.zeros(kin.nq)) - shoulder))
        if not (np.isfinite(robot_arm_length) and robot_arm_length > 0):
            raise ValueError(f"robot_arm_length: expected a positive length (m), got {robot_arm_length!r}")
        scale = robot_arm_length / human_arm_length
        home_tool = kin.forward_kinematics(load_home_configuration())
        if offset is None:
            offset = home_tool - scale * np.asarray(NOMINAL_HAND_POSITION)
        if lower is None:
            lower = home_tool + np.asarray(_BOX_BELOW)
        if upper is None:
            upper = home_tool + np.asarray(_BOX_ABOVE)
        return cls(
            scale=float(scale),
            offset=np.asarray(offset, dtype=float),
            lower=np.asarray(lower, dtype=float),
            upper=np.asarray(upper, dtype=float),
            shoulder=shoulder,
            min_radius=min_radius_fraction * robot_arm_length,
            max_radius=max_radius_fraction * robot_arm_length,
        )

    def clip(self, target: np.ndarray) -> np.ndarray:
        """Bring robot-frame targets (shape (3,) or (n, 3)) inside the box, then the reach shell."""
        p = np.clip(np.asarray(target, dtype=float), self.lower, self.upper)
        rel = p - self.shoulder
        r = np.linalg.norm(rel, axis=-1, keepdims=True)
        safe_r = np.where(r > 0, r, 1.0)
        clipped_r = np.clip(r, self.min_radius, self.max_radius)
        # A target exactly at the shoulder has no direction: send it straight forward.
        direction = np.where(r > 0, rel / safe_r, np.array([1.0, 0.0, 0.0]))
        return self.shoulder + direction * clipped_r

    def to_robot(self, position: np.ndarray) -> np.ndarray:
        """Human shoulder-frame position(s) (m), shape (3,) or (n, 3), to reachable robot targets."""
        p = np.asarray(position, dtype=float)
        if p.shape[-1:] != (3,) or p.ndim > 2:
            raise ValueError(f"position: expected shape (3,) or (n, 3) in metres, got {p.shape}")
        return self.clip(self.scale * p + self.offset)

    def to_robot_point(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """:meth:`to_robot` of one position, in plain floats: the controller's per-sample path.

        The same operations in the same order as the array form (so the same numbers to the last
        bit), without the dozen numpy calls that cost ~13 us for three coordinates.
        """
        lo, hi, c = self._bounds
        s, off = self.scale, self._offset
        px = min(max(s * x + off[0], lo[0]), hi[0]) - c[0]
        py = min(max(s * y + off[1], lo[1]), hi[1]) - c[1]
        pz = min(max(s * z + off[2], lo[2]), hi[2]) - c[2]
        r = math.sqrt(px * px + py * py + pz * pz)
        if r == 0.0:  # at the shoulder: no direction, straight forward (as clip does); NaN passes on
            return c[0] + self.min_radius, c[1], c[2]
        radius = min(max(r, self.min_radius), self.max_radius)
        return c[0] + px / r * radius, c[1] + py / r * radius, c[2] + pz / r * radius

    def to_human(self, target: np.ndarray) -> np.ndarray:
        """Inverse of the scaling and offset (no clipping): robot target(s) back to the shoulder frame."""
        p = np.asarray(target, dtype=float)
        if p.shape[-1:] != (3,) or p.ndim > 2:
            raise ValueError(f"target: expected shape (3,) or (n, 3) in metres, got {p.shape}")
        return (p - self.offset) / self.scale
