"""The arm registry: every arm neurogaze can steer, as data (description, joints, posture, gains).

An arm is a row of :data:`ARMS`, not code: its description file, the joints eq. (25) moves, the
reference posture ``q_r`` and gains ``K_1``, ``K_2``, and the end-effector link.  Everything else is
read from the description (joint position and velocity limits, effort limits) or computed from its
kinematics (shoulder, reach, stretched-out posture, workspace box: :mod:`shared.robot.reach`).
MuJoCo and Pinocchio load the same description (:mod:`shared.robot.description`); the tests prove
their forward kinematics agree to 1e-9 m on every arm.

========  ==========================  ============================================================
name      arm                          description
========  ==========================  ============================================================
pa10      Mitsubishi PA-10 (PA10-7C)  ``shared/robot/pa10.xml`` (packaged MJCF; the paper's arm)
panda     Franka Emika Panda          example-robot-data ``panda_description/urdf/panda.urdf``
xarm7     UFactory xArm7              example-robot-data ``xarm_description/urdf/xarm7.urdf``
ur5       Universal Robots UR5        example-robot-data ``ur_description/urdf/ur5_robot.urdf``
jaco      Kinova Jaco 2 (j2s6s200)    example-robot-data ``kinova_description/robots/kinova.urdf``
so101     SO-101 (TheRobotStudio)     example-robot-data ``so_arm_description/urdf/so101.urdf``
========  ==========================  ============================================================

The names are fixed: scripts, configs and the catalog refer to them.  The PA-10 needs nothing beyond
the package; the others need the ``arms`` extra (``pip install neurogaze[arms]``), and asking for one
without it raises :class:`ArmsExtraMissing` naming the extra.

The derived values cost seconds (the reach about 1 s, the box 1-5 s: thousands of eq. (25) steady
states), so each is kept, once computed, in ``$NEUROGAZE_CACHE_DIR/arms`` (default
``$XDG_CACHE_HOME/neurogaze/arms``, i.e. ``~/.cache/neurogaze/arms``) under a hash of everything
it depends on: the description text, ``q_r``, the task joints, the settings and the source of
:mod:`shared.robot.reach` and :mod:`shared.robot.workspace`.  Any change recomputes; a cache that
cannot be read or written is simply not used.  Services starting with an arm so read it in
milliseconds.

Joints and postures (why each)
------------------------------
* **pa10**: S1, S2, S3, E1, the paper's ``d = 4`` (Section III-C), redundancy 1; wrist held by a
  proportional law; ``q_r`` the elbow-down ``home`` keyframe of ``pa10.xml``.
* **panda**, **xarm7**: all seven joints (redundancy 4).  Their hands sit 0.1-0.2 m off the wrist
  centre, so holding the wrist still while four joints move would swing the hand around; with all
  seven the null-space term of eq. (25) pulls every joint, wrist included, toward ``q_r``.
* **ur5**: shoulder pan, shoulder lift, elbow, wrist 1, like the PA-10's four: a yaw joint and a
  planar three-link chain, redundancy 1; wrists 2 and 3 held.
* **jaco**: joints 1-4 (base, shoulder, elbow, first wrist roll), redundancy 1; joints 5, 6 held.
* **so101**: shoulder pan, shoulder lift, elbow flex, wrist flex (yaw plus a planar three-link
  chain), redundancy 1; wrist roll held; the jaw is fixed closed.

``q_r`` puts the tool in front of the shoulder at about three quarters of the reach, the elbow bent
well away from the stretched-out singularity and every joint far from its limits.  The PA-10 keeps
the paper's elbow-down formation.  The others keep the elbow-up formation their joint ranges and
makers' ready poses have (the Panda's joint 4 and the xArm7's joint 4 bend one way only; the UR5,
Jaco and SO-101 ready poses are elbow-up, which also keeps the elbow clear of the table they stand
on); eq. (25)'s null-space term holds whichever formation ``q_r`` has.  The gains are the PA-10's
(``K_1`` = 50/s, ``K_2`` = 5/s) on every arm: they are rates (1/s), independent of the arm's size.

Limits: position and velocity limits are the description's (the PA-10's velocity limit is its MJCF's
conservative 1 rad/s).  A URDF gives no acceleration limit: each joint gets ``v_max / 0.25 s``, the
PA-10's ratio (1 rad/s, 4 rad/s^2).  The damping of the pseudo-inverse scales with the arm's size:
``w_0 = 0.03 (L / L_pa10)^3`` m^3 and ``lambda_max = 0.04 (L / L_pa10)`` m, ``L`` the reach, the
PA-10's own values at the ratio 1.

API (for the services, the command line, the benchmarks)
--------------------------------------------------------
::

    from shared.robot.arms import ARM_NAMES, get_arm
    arm = get_arm("panda")                 # ValueError for an unknown name, ArmsExtraMissing without the extra
    controller = arm.controller()          # ArmController; or arm.controller(ControllerConfig(k1=80.0))
    simulator = arm.simulator()            # Simulator at q_r; same keywords as Simulator
    workspace = arm.workspace_map(human_arm_length=0.676)   # WorkspaceMap (scale, offset, box, shell)
    kinematics = arm.kinematics()          # Pinocchio FK and Jacobian of the frame "tcp"
    arm.summary()                          # the figures `neurogaze robot arms --json` prints
    run_closed_loop("figure8", 5.0, arm="panda")            # shared.robot.tracking, as robot track

A service wiring ``--arm`` / ``[robot] arm``: validate the name against :data:`ARM_NAMES` (the
command line keeps a copy, ``services.cli.robot.ARM_CHOICES``, so ``--help`` loads neither library;
a test keeps them equal), then build every piece from the same ``get_arm(name)``.  The joint state
and command messages carry ``arm.n_joints`` values in ``arm.joints`` order (7 on the PA-10, Panda and
xArm7, 6 on the UR5 and Jaco, 5 on the SO-101); the controller refuses a state of the wrong length.
The live view's stick figure is ``arm.kinematics().joint_positions(q)`` plus the tool point.

Everything defaults to the PA-10 where an arm is optional (``ArmController()``, ``Simulator()``,
``WorkspaceMap.from_arm_lengths()``, ``run_closed_loop(...)``), so code written for it is unchanged;
each of those also takes ``arm=`` (an :class:`Arm` or a name).  ``get_arm`` returns one shared,
cached :class:`Arm` per name: loading an arm's description costs milliseconds, its MuJoCo model up
to a second (meshes), its workspace box about a second (computed on first use); the
objects it hands out (controllers, simulators, kinematics) are fresh each call.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import threading
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np
import pinocchio as pin

from shared.robot import description as _desc
from shared.robot.description import ArmsExtraMissing
from shared.robot.model import (
    END_EFFECTOR,
    JOINT_NAMES,
    MODEL_PATH,
    JointLimits,
    Kinematics,
    load_home_configuration,
    load_joint_limits,
    load_mujoco_model,
    load_pinocchio_model,
)

if TYPE_CHECKING:  # imported lazily at run time: they import this module
    from shared.robot.controller import ArmController, ControllerConfig
    from shared.robot.simulator import Simulator
    from shared.robot.workspace import WorkspaceMap

__all__ = [
    "ARMS",
    "ARM_NAMES",
    "Arm",
    "ArmSpec",
    "ArmsExtraMissing",
    "DEFAULT_ARM",
    "get_arm",
]

#: The arm everything defaults to: the paper's.
DEFAULT_ARM = "pa10"
# Acceleration limit from the velocity limit: reach v_max in this time (the PA-10's 1 rad/s, 4 rad/s^2).
_ACCELERATION_TIME = 0.25
# The workspace box keeps every joint this far (rad) from its limits at the targets it admits: more
# than the controller's 2-degree braking margin, so a settled target never leans on the braking curve.
_BOX_JOINT_MARGIN = 0.1
# Lowest target height, as a fraction of the reach above the surface the arm stands on (z = 0): the
# tool, and the hand around it, stays clear of the table (4 cm on the SO-101, 10 cm on the PA-10).
_FLOOR_CLEARANCE = 0.1
# Bumped when the derivation changes in a way the cache key (description, posture, settings and the
# source of reach.py and workspace.py) would not see.
_DERIVATION_VERSION = 1
# The PA-10's damping settings (controller.py) at the PA-10's reach; other arms scale them by size.
_PA10_MANIPULABILITY_THRESHOLD = 0.03
_PA10_MAX_DAMPING = 0.04


@dataclass(frozen=True)
class ArmSpec:
    """One row of the registry: what cannot be read from the description or computed from it.

    Attributes
    ----------
    name : str
        Registry name (``pa10``, ``panda``, ...).
    title : str
        Maker and model.
    description : str
        The description file: a URDF path inside example-robot-data's ``robots/`` folder, or
        ``pa10.xml`` (packaged MJCF) for the PA-10.
    joints : tuple of str
        The arm joints, in kinematic order; any other joint of the file is fixed at zero.
    n_task : int
        ``d`` of eq. (25): the first ``n_task`` joints follow the target; the rest are held at ``q_r``.
    end_effector : str
        The description's link (site, on the MJCF) whose origin is ``Z``.
    q_ref : tuple of float
        Reference posture ``q_r`` (rad); None for the PA-10, whose MJCF keyframe ``home`` holds it.
    k1, k2 : float
        Gains ``K_1``, ``K_2`` of eq. (25) (1/s), as multiples of the identity.
    posture_joints : tuple of int
        Indices of the shoulder, elbow and wrist joints whose origins measure the elbow formation.
    """

    name: str
    title: str
    description: str
    joints: tuple[str, ...]
    n_task: int
    end_effector: str
    q_ref: tuple[float, ...] | None
    k1: float = 50.0
    k2: float = 5.0
    posture_joints: tuple[int, int, int] = (1, 3, 5)

    @property
    def packaged(self) -> bool:
        """True for a description shipped with neurogaze (the PA-10's MJCF)."""
        return self.description.endswith(".xml")


def _deg(*values: float) -> tuple[float, ...]:
    return tuple(math.radians(v) for v in values)


#: The registry, by name.  Postures in degrees where they were chosen (see the module notes).
ARMS: dict[str, ArmSpec] = {
    spec.name: spec
    for spec in (
        ArmSpec(
            name="pa10",
            title="Mitsubishi PA-10 (PA10-7C)",
            description="pa10.xml",
            joints=JOINT_NAMES,
            n_task=4,
            end_effector=END_EFFECTOR,
            q_ref=None,  # the MJCF keyframe "home": S2 70 deg, E1 -50 deg (elbow-down)
            posture_joints=(1, 3, 5),
        ),
        ArmSpec(
            name="panda",
            title="Franka Emika Panda",
            description="panda_description/urdf/panda.urdf",
            joints=tuple(f"panda_joint{i}" for i in range(1, 8)),
            n_task=7,
            end_effector="panda_hand_tcp",
            q_ref=_deg(0.0, 20.0, 0.0, -80.0, 0.0, 100.0, 45.0),
            posture_joints=(1, 3, 5),
        ),
        ArmSpec(
            name="xarm7",
            title="UFactory xArm7",
            description="xarm_description/urdf/xarm7.urdf",
            joints=tuple(f"joint{i}" for i in range(1, 8)),
            n_task=7,
            end_effector="link_eef",
            q_ref=_deg(0.0, 10.0, 0.0, 80.0, 0.0, 70.0, 0.0),
            posture_joints=(1, 3, 5),
        ),
        ArmSpec(
            name="ur5",
            title="Universal Robots UR5",
            description="ur_description/urdf/ur5_robot.urdf",
            joints=("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                    "wrist_3_joint"),
            n_task=4,
            end_effector="tool0",
            q_ref=_deg(0.0, -60.0, 80.0, -110.0, -90.0, 0.0),
            posture_joints=(1, 2, 3),
        ),
        ArmSpec(
            name="jaco",
            title="Kinova Jaco 2, 6 joints, spherical wrist (j2s6s200)",
            description="kinova_description/robots/kinova.urdf",
            joints=tuple(f"j2s6s200_joint_{i}" for i in range(1, 7)),
            n_task=4,
            end_effector="j2s6s200_end_effector",
            q_ref=_deg(270.0, 200.0, 120.0, 180.0, 115.0, 0.0),
            posture_joints=(1, 2, 4),
        ),
        ArmSpec(
            name="so101",
            title="SO-101 (TheRobotStudio, LeRobot)",
            description="so_arm_description/urdf/so101.urdf",
            joints=("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll"),
            n_task=4,
            end_effector="gripper_frame_link",
            q_ref=_deg(0.0, -10.0, 20.0, 20.0, 0.0),
            posture_joints=(1, 2, 3),
        ),
    )
}
#: The registered names, in the order ``neurogaze robot arms`` lists them.
ARM_NAMES: tuple[str, ...] = tuple(ARMS)


class Arm:
    """A registered arm, loaded: its two models, limits, posture and derived workspace.

    Get one with :func:`get_arm` (cached per name) rather than constructing it.  Attributes that
    cost something (the MuJoCo model, the reach, the box) are computed on first use and kept.

    Parameters
    ----------
    spec : ArmSpec
        The registry row.
    """

    def __init__(self, spec: ArmSpec) -> None:
        self.spec = spec
        self.name = spec.name
        self._lock = threading.Lock()
        if spec.packaged:
            self.description_path = MODEL_PATH
            self.source = f"neurogaze shared/robot/{spec.description}"
            self._urdf = None
            self._pin_model = load_pinocchio_model()
            mj = load_mujoco_model()
            self._mujoco = mj
            self.limits = load_joint_limits(mj)
            self.q_ref = load_home_configuration(mj)
        else:
            root = _desc.example_robot_data_root()
            self.description_path = root / "robots" / spec.description
            self.source = f"example-robot-data {_desc.example_robot_data_version()} robots/{spec.description}"
            self._urdf = _desc.prepare_urdf(self.description_path, spec.joints, root)
            self._pin_model = _desc.pinocchio_model_from_urdf(self._urdf, spec.end_effector, spec.joints)
            self._mujoco = None
            model = self._pin_model
            velocity = np.array(model.velocityLimit, dtype=float)
            if not np.all(velocity > 0):
                raise ValueError(f"{self.source}: expected a positive velocity limit on every joint, got {velocity.tolist()}")
            self.limits = JointLimits(
                lower=np.array(model.lowerPositionLimit, dtype=float),
                upper=np.array(model.upperPositionLimit, dtype=float),
                velocity=velocity,
                acceleration=velocity / _ACCELERATION_TIME,
            )
            assert spec.q_ref is not None
            self.q_ref = np.array(spec.q_ref, dtype=float)
        n = len(spec.joints)
        if self.q_ref.shape != (n,) or np.any(self.q_ref < self.limits.lower) or np.any(self.q_ref > self.limits.upper):
            raise ValueError(f"arm {self.name}: q_ref must hold {n} angles inside the joint limits, got {self.q_ref.tolist()}")
        if not 3 <= spec.n_task <= n:
            raise ValueError(f"arm {self.name}: n_task must be between 3 and {n}, got {spec.n_task}")

    # ------------------------------------------------------------------ facts
    @property
    def joints(self) -> tuple[str, ...]:
        """The arm joints, in kinematic order."""
        return self.spec.joints

    @property
    def n_joints(self) -> int:
        """How many joints the models hold (``n``)."""
        return len(self.spec.joints)

    @property
    def n_task(self) -> int:
        """``d`` of eq. (25)."""
        return self.spec.n_task

    @property
    def task_joints(self) -> tuple[str, ...]:
        """The joints eq. (25) moves (the first ``d``)."""
        return self.spec.joints[: self.spec.n_task]

    @property
    def end_effector(self) -> str:
        """The description's end-effector link (site ``tcp`` on the PA-10's MJCF)."""
        return self.spec.end_effector

    @property
    def urdf_text(self) -> str | None:
        """The prepared URDF both libraries load (None for the PA-10's MJCF)."""
        return self._urdf

    @property
    def pinocchio_model(self) -> pin.Model:
        """The shared Pinocchio model (read-only: algorithms write to their own ``Data``)."""
        return self._pin_model

    def kinematics(self) -> Kinematics:
        """A fresh :class:`~shared.robot.model.Kinematics` (own work area) of the frame ``tcp``."""
        return Kinematics(self._pin_model, END_EFFECTOR)

    @property
    def mujoco_model(self) -> mujoco.MjModel:
        """The shared MuJoCo model (built on first use; :class:`Simulator` works on a copy)."""
        with self._lock:
            if self._mujoco is None:
                home = self.home_position
                self._mujoco = _desc.mujoco_model_from_urdf(
                    self._urdf or "",
                    self.spec.end_effector,
                    self.spec.joints,
                    _desc.SimulationParts(
                        q_home=self.q_ref.tolist(),
                        velocity_limit=self.limits.velocity.tolist(),
                        effort_limit=np.array(self._pin_model.effortLimit, dtype=float).tolist(),
                        camera_target=[0.6 * home[0], 0.6 * home[1], 0.6 * home[2]],
                        camera_distance=2.0 * self.reach,
                    ),
                )
            return self._mujoco

    @cached_property
    def home_position(self) -> np.ndarray:
        """``Z(q_r)`` (m): where the tool is at the reference posture."""
        return self.kinematics().forward_kinematics(self.q_ref)

    @cached_property
    def shoulder(self) -> np.ndarray:
        """Centre (m) of the reach shell (:func:`shared.robot.reach.shoulder_centre`)."""
        from shared.robot.reach import shoulder_centre

        return shoulder_centre(self.kinematics(), self.q_ref)

    @cached_property
    def _reach(self) -> tuple[float, np.ndarray]:
        cached = self._cached("reach")
        if cached is not None:
            return float(cached["reach"]), np.array(cached["stretched"], dtype=float)
        from shared.robot.reach import arm_reach

        reach, stretched = arm_reach(self.kinematics(), self.shoulder, self.q_ref, self.n_task,
                                     self.limits.lower, self.limits.upper)
        self._store("reach", {"reach": reach, "stretched": stretched.tolist()})
        return reach, stretched

    # ------------------------------------------------------------------ derived-value cache
    @cached_property
    def _cache_key(self) -> str:
        """Hash of everything the derived values depend on: description, posture, settings, code."""
        from shared.robot import reach as reach_module

        described = self._urdf if self._urdf is not None else self.description_path.read_text()
        parts = {
            "version": _DERIVATION_VERSION,
            "name": self.name,
            "description": described,
            "q_ref": self.q_ref.tolist(),
            "n_task": self.n_task,
            "posture_joints": list(self.spec.posture_joints),
            "settings": [_BOX_JOINT_MARGIN, _FLOOR_CLEARANCE],
            "code": Path(reach_module.__file__).read_text(),
            "workspace": Path(__file__).with_name("workspace.py").read_text(),
        }
        return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:20]

    def _cache_file(self) -> Path | None:
        root = os.environ.get("NEUROGAZE_CACHE_DIR")
        if root:
            base = Path(root)
        else:
            xdg = os.environ.get("XDG_CACHE_HOME")
            base = (Path(xdg) if xdg else Path.home() / ".cache") / "neurogaze"
        return base / "arms" / f"{self.name}-{self._cache_key}.json"

    def _cached(self, field_name: str) -> dict[str, Any] | None:
        try:
            path = self._cache_file()
            if path is None or not path.is_file():
                return None
            value = json.loads(path.read_text()).get(field_name)
            return value if isinstance(value, dict) else None
        except (OSError, ValueError):
            return None  # unreadable or corrupt: recompute

    def _store(self, field_name: str, value: dict[str, Any]) -> None:
        try:
            path = self._cache_file()
            if path is None:
                return
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                content = json.loads(path.read_text()) if path.is_file() else {}
            except ValueError:
                content = {}
            content[field_name] = value
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(content))
            os.replace(tmp, path)  # atomic: a concurrent reader sees the old file or the new one
        except OSError:
            pass  # a read-only home: the values are recomputed next time

    @property
    def reach(self) -> float:
        """Largest shoulder-to-tool distance (m) the task joints reach (the map's ``L_robot``)."""
        return self._reach[0]

    @property
    def stretched_configuration(self) -> np.ndarray:
        """The posture (rad) that attains :attr:`reach`: the stretched-out singularity."""
        return self._reach[1].copy()

    @property
    def manipulability_threshold(self) -> float:
        """``w_0`` (m^3) of the damped pseudo-inverse, scaled from the PA-10's by ``(L / L_pa10)^3``."""
        return _PA10_MANIPULABILITY_THRESHOLD * self._size_ratio**3

    @property
    def max_damping(self) -> float:
        """``lambda_max`` (m), scaled from the PA-10's by ``L / L_pa10``."""
        return _PA10_MAX_DAMPING * self._size_ratio

    @cached_property
    def _size_ratio(self) -> float:
        return 1.0 if self.name == DEFAULT_ARM else self.reach / get_arm(DEFAULT_ARM).reach

    def elbow_height(self, q: np.ndarray, kinematics: Kinematics | None = None) -> float:
        """Signed height (m) of the shoulder-wrist line above the elbow: positive is elbow-down."""
        from shared.robot.reach import elbow_below_line

        return elbow_below_line(kinematics or self.kinematics(), q, self.spec.posture_joints)

    @property
    def elbow_down(self) -> bool:
        """The formation ``q_r`` has (and eq. (25)'s null-space term keeps)."""
        return self.elbow_height(self.q_ref) > 0.0

    @cached_property
    def box(self) -> "Any":
        """The derived :class:`~shared.robot.reach.ReachableBox` (computed on first use, 1-5 s, then cached)."""
        from shared.robot.reach import ReachableBox, derive_box
        from shared.robot.workspace import WorkspaceMap

        cached = self._cached("box")
        if cached is not None:
            return ReachableBox(lower=np.array(cached["lower"], dtype=float), upper=np.array(cached["upper"], dtype=float),
                                checked_points=int(cached["checked_points"]), shrink_rounds=int(cached["shrink_rounds"]))

        kin = self.kinematics()
        shell = WorkspaceMap.shell_for_reach(self.reach)
        centre = self.shoulder

        def clip(points: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
            return WorkspaceMap.clip_to(points, lower, upper, centre, shell[0], shell[1])

        box = derive_box(
            kin,
            self.q_ref,
            self.n_task,
            self.limits.lower,
            self.limits.upper,
            clip,
            margin=_BOX_JOINT_MARGIN,
            posture=lambda q: self.elbow_height(q, kin),
            step=0.01 * self.reach,
            max_extent=self.reach,
            floor=_FLOOR_CLEARANCE * self.reach,
        )
        self._store("box", {"lower": box.lower.tolist(), "upper": box.upper.tolist(),
                            "checked_points": box.checked_points, "shrink_rounds": box.shrink_rounds})
        return box

    # ------------------------------------------------------------------ what it builds
    def controller(self, config: "ControllerConfig | None" = None) -> "ArmController":
        """An :class:`~shared.robot.controller.ArmController` for this arm (the arm's gains by default)."""
        from shared.robot.controller import ArmController

        return ArmController(config, arm=self)

    def simulator(self, **kwargs: Any) -> "Simulator":
        """A :class:`~shared.robot.simulator.Simulator` of this arm (keywords as ``Simulator``'s)."""
        from shared.robot.simulator import Simulator

        return Simulator(arm=self, **kwargs)

    def workspace_map(self, **kwargs: Any) -> "WorkspaceMap":
        """The :class:`~shared.robot.workspace.WorkspaceMap` of Section III-C for this arm.

        Keywords as :meth:`WorkspaceMap.from_arm_lengths` (``human_arm_length``, ``offset``, ...).
        """
        from shared.robot.workspace import WorkspaceMap

        return WorkspaceMap.from_arm_lengths(arm=self, **kwargs)

    def summary(self) -> dict[str, object]:
        """What ``neurogaze robot arms --json`` prints for this arm (computes the reach)."""
        return {
            "name": self.name,
            "title": self.spec.title,
            "source": self.source,
            "joints": list(self.joints),
            "task_joints": list(self.task_joints),
            "redundancy": self.n_task - 3,
            "end_effector": self.end_effector,
            "reach_m": round(self.reach, 4),
            "shoulder_m": [round(float(v), 4) for v in self.shoulder],
            "q_ref_rad": [round(float(v), 6) for v in self.q_ref],
            "home_m": [round(float(v), 4) for v in self.home_position],
            "elbow": "down" if self.elbow_down else "up",
            "velocity_limit_rad_s": [round(float(v), 4) for v in self.limits.velocity],
        }

    def __repr__(self) -> str:
        return f"Arm({self.name!r}, {self.source!r})"


@functools.lru_cache(maxsize=None)
def _load(name: str) -> Arm:
    return Arm(ARMS[name])


def get_arm(name: "str | Arm | None" = None) -> Arm:
    """The registered arm ``name`` (the PA-10 for None), loaded once per process.

    Raises
    ------
    ValueError
        For a name not in :data:`ARM_NAMES` (the message lists them).
    ArmsExtraMissing
        For an arm other than the PA-10 when the ``arms`` extra is not installed.
    """
    if isinstance(name, Arm):
        return name
    key = DEFAULT_ARM if name is None else str(name)
    if key not in ARMS:
        raise ValueError(f"arm: expected one of {', '.join(ARM_NAMES)}, got {name!r}")
    return _load(key)
