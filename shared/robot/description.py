"""One robot description file, turned into a Pinocchio model and a MuJoCo simulation model.

The PA-10 of the paper is described by ``pa10.xml`` (an MJCF file both libraries read as it is, see
:mod:`shared.robot.model`).  The other arms come from URDF files of the ``example-robot-data`` wheel
(the Pinocchio team's collection; ``pip install neurogaze[arms]``).  This module reads such a URDF
once into a text that **both** libraries then parse, Pinocchio with ``buildModelFromXML`` and MuJoCo
with ``MjSpec.from_string``; the same text, so a disagreement between the two can only be a parser's:

* ``package://example-robot-data/...`` mesh paths become absolute paths into the installed wheel
  (neither library resolves ROS package paths by itself);
* joints the position task never moves (the Panda's fingers, the SO-101's jaw) become ``fixed`` at
  zero, so both models hold the arm joints only, in kinematic order;
* ``continuous`` joints become ``revolute`` with the limits the file gives (+-2 pi on the Jaco):
  Pinocchio would otherwise model them as unit complex numbers (two coordinates per joint) and MuJoCo
  as unlimited hinges, and the controller needs one angle and one range per joint.

Meshes: why the collision meshes, and COLLADA converted in memory
-----------------------------------------------------------------
MuJoCo's URDF reader drops the ``<visual>`` elements (``discardvisual``) and keeps the
``<collision>`` geometry, and it cannot decode COLLADA (``.dae``).  The collision meshes are STL on
the Panda, the xArm7 (whose URDF uses the same STL files for both), the UR5 and the SO-101 (the same
files too), so MuJoCo draws the arm from exactly the geometry the URDF gives it, unchanged.  Only the
Jaco's meshes are all COLLADA: its triangles are read with ``trimesh`` (through ``pycollada``, both
in the ``arms`` extra) and handed to MuJoCo as vertex and face arrays, in memory.  We rejected the
other two routes: converting the visual ``.dae`` meshes of the Panda and UR5 too would buy colour
for three times the load time and two more conversions to keep right; writing converted files or a
generated MJCF into the package would have to follow every release of the wheel, whereas the URDF
read at load time always matches the installed meshes.  Every geom is visual only (``contype`` and
``conaffinity`` 0), as in ``pa10.xml``: the physics is the arm's rigid-body dynamics, deterministic
and fast, and the workspace map keeps the tool above the floor.

The simulation parts a URDF cannot say are added to the MuJoCo model here, the same for every arm:
physics at 1 kHz with ``implicitfast`` (as ``pa10.xml``), the motors' rotor inertia behind each
joint (:data:`JOINT_ARMATURE`), one velocity servo per joint (gain from the joint's inertia at the
reference posture, armature included; range the URDF velocity limit, force range its effort
limit), gravity compensation on every moving body and no joint damping or friction (the URDF's, as
the xArm7's ``<dynamics damping friction>``, are what a servo driver's integral velocity loop
cancels in steady state, as it cancels gravity; a proportional MuJoCo servo would lag behind them,
and one stiff enough to beat the xArm7's 1 N m of dry friction went unstable), a site ``tcp`` at
the end-effector link, the ``home`` keyframe, a floor, a light and a camera ``front`` framed on the
arm.

Why the armature: a URDF gives the links' inertia and nothing of the motors, and without them a
joint-space mode can weigh almost nothing.  On the xArm7 at home, joints 1 and 3 turn about one
vertical axis, and turning them against each other moves only the small link between them (the
mass matrix's smallest eigenvalue is 1.4e-4 kg m^2 against 1.5 for the largest).  Servos with
diagonal gains then fought each other through that mode: a command of -1.5 rad/s on joint 1 alone
left it turning at +2.9 rad/s with both servos at their force limits, and in live sessions the
arm swung about its base, 0.3 m from the targets it was given (the Panda alike, less).  With the
rotor inertia every joint has, that mode weighs what a real arm's does, and every joint of every
arm follows a velocity command to 2e-3 rad/s (tested).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np
import pinocchio as pin

__all__ = [
    "ARMS_EXTRA",
    "ArmsExtraMissing",
    "example_robot_data_root",
    "example_robot_data_version",
    "mujoco_model_from_urdf",
    "pinocchio_model_from_urdf",
    "prepare_urdf",
]

#: The optional dependency group that brings the URDF descriptions.
ARMS_EXTRA = "arms"
_DISTRIBUTION = "example-robot-data"
_PACKAGE_PREFIX = "package://example-robot-data/"
# Velocity servo time constant (s) for the gains kv = M_ii(q_r) / tau: about what the PA-10's
# hand-tuned gains give (S1: kv 1500 on ~1 kg m^2), a few physics steps.
_SERVO_TIME_CONSTANT = 0.001

# Reflected rotor inertia (kg m^2) added to every joint of a URDF-built arm: a URDF gives the links'
# inertia only.  0.1 as MuJoCo Menagerie's models of these arms use (its SO-ARM100: joint armature 0.1).
JOINT_ARMATURE = 0.1

# Servo gains of joints whose inertia at q_r is tiny (the last wrist roll of a small arm) get at least
# this, so they still follow their command within a period.
_MIN_SERVO_GAIN = 1e-3


class ArmsExtraMissing(ImportError):
    """An arm other than the PA-10 was asked for without the ``arms`` extra installed."""


def example_robot_data_root() -> Path:
    """The ``share/example-robot-data`` folder of the installed wheel (holds ``robots/``).

    Raises
    ------
    ArmsExtraMissing
        When the wheel is not installed; the message names the extra that installs it.
    """
    try:
        dist = metadata.distribution(_DISTRIBUTION)
    except metadata.PackageNotFoundError as exc:
        raise ArmsExtraMissing(
            f"arm descriptions: expected the {_DISTRIBUTION!r} package, which is not installed; "
            f"install the optional extra with: pip install 'neurogaze[{ARMS_EXTRA}]'"
        ) from exc
    root = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data")))
    if not (root / "robots").is_dir():
        raise ArmsExtraMissing(
            f"arm descriptions: {_DISTRIBUTION} {dist.version} has no robots/ folder under {root}; "
            f"reinstall with: pip install --force-reinstall 'neurogaze[{ARMS_EXTRA}]'"
        )
    return root


def example_robot_data_version() -> str:
    """Version of the installed ``example-robot-data`` wheel (raises :class:`ArmsExtraMissing`)."""
    example_robot_data_root()
    return metadata.version(_DISTRIBUTION)


def prepare_urdf(path: str | Path, joints: Sequence[str], root: Path | None = None) -> str:
    """The URDF text both libraries load: package paths resolved, unused joints fixed.

    Parameters
    ----------
    path : str or Path
        The URDF file.
    joints : sequence of str
        The joints that stay movable, in kinematic order; every other non-fixed joint becomes fixed
        at zero.
    root : Path, optional
        What ``package://example-robot-data/`` stands for; the installed wheel's folder by default.

    Raises
    ------
    ValueError
        When a joint of ``joints`` is missing from the file or is not a revolute/continuous joint.
    """
    urdf = ET.parse(str(path)).getroot()
    base = str(root if root is not None else example_robot_data_root()).rstrip("/") + "/"
    wanted = set(joints)
    found: set[str] = set()
    for joint in urdf.iter("joint"):
        kind = joint.get("type")
        name = joint.get("name", "")
        if kind is None:  # a <joint> inside <transmission>: not part of the kinematic tree
            continue
        if name in wanted:
            if kind not in ("revolute", "continuous"):
                raise ValueError(f"{path}: joint {name!r}: expected a revolute or continuous joint, got {kind!r}")
            if kind == "continuous":
                limit = joint.find("limit")
                if limit is None or limit.get("lower") is None or limit.get("upper") is None:
                    raise ValueError(f"{path}: continuous joint {name!r}: expected <limit lower= upper=> to use")
                joint.set("type", "revolute")
            found.add(name)
        elif kind != "fixed":
            joint.set("type", "fixed")
    missing = [j for j in joints if j not in found]
    if missing:
        raise ValueError(f"{path}: expected joints {list(joints)}, missing {missing}")
    for mesh in urdf.iter("mesh"):
        filename = mesh.get("filename", "")
        if filename.startswith(_PACKAGE_PREFIX):
            mesh.set("filename", base + filename[len(_PACKAGE_PREFIX):])
    return ET.tostring(urdf, encoding="unicode")


def pinocchio_model_from_urdf(text: str, end_effector: str, joints: Sequence[str]) -> pin.Model:
    """Pinocchio's model of the prepared URDF, with an operational frame ``tcp`` at ``end_effector``.

    The frame ``tcp`` is the end-effector point ``Z`` of eq. (25) for every arm (``pa10.xml`` names
    its site so); it copies the placement of the URDF link ``end_effector``.
    """
    model = pin.buildModelFromXML(text)
    names = tuple(model.names[1:])
    if names != tuple(joints) or model.nq != len(joints):
        raise ValueError(f"robot description (Pinocchio): expected joints {tuple(joints)}, got {names} (nq {model.nq})")
    if not model.existFrame(end_effector):
        raise ValueError(f"robot description (Pinocchio): expected a link {end_effector!r} for the end-effector")
    parent = model.getFrameId(end_effector)
    frame = model.frames[parent]
    model.addFrame(pin.Frame("tcp", frame.parentJoint, parent, frame.placement, pin.FrameType.OP_FRAME))
    return model


@dataclass(frozen=True)
class SimulationParts:
    """What :func:`mujoco_model_from_urdf` adds to the URDF for the simulator.

    Attributes
    ----------
    q_home : sequence of float
        The ``home`` keyframe: the reference posture ``q_r`` (rad).
    velocity_limit, effort_limit : sequence of float
        Servo command range (rad/s) and force range (N m) per joint; an effort of 0 means unlimited.
    camera_target : sequence of float
        Point (m) the ``front`` camera looks at.
    camera_distance : float
        Its distance (m) from that point.
    """

    q_home: Sequence[float]
    velocity_limit: Sequence[float]
    effort_limit: Sequence[float]
    camera_target: Sequence[float]
    camera_distance: float


def _collada_triangles(path: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        import trimesh  # through pycollada; both in the arms extra
    except ImportError as exc:
        raise ArmsExtraMissing(
            f"COLLADA mesh {path}: expected the 'trimesh' and 'pycollada' packages; "
            f"install the optional extra with: pip install 'neurogaze[{ARMS_EXTRA}]'"
        ) from exc
    mesh = trimesh.load(path, force="mesh")  # the scene graph's transforms applied, metres
    return np.asarray(mesh.vertices, dtype=float), np.asarray(mesh.faces, dtype=np.int32)


def _camera_axes(direction: np.ndarray) -> list[float]:
    """``xyaxes`` of a camera at ``target + direction`` looking at the target, image up toward +z."""
    z = direction / np.linalg.norm(direction)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return [*x.tolist(), *y.tolist()]


def mujoco_model_from_urdf(text: str, end_effector: str, joints: Sequence[str], parts: SimulationParts) -> mujoco.MjModel:
    """MuJoCo's model of the prepared URDF, with the simulation parts of the module notes.

    Parameters
    ----------
    text : str
        From :func:`prepare_urdf`.
    end_effector : str
        URDF link carrying the site ``tcp``.
    joints : sequence of str
        The arm joints, in kinematic order (checked against what MuJoCo built).
    parts : SimulationParts
        Posture, limits and camera framing.
    """
    spec = mujoco.MjSpec.from_string(text)
    # Keep every URDF link as a body, so the end-effector link exists as the URDF puts it and the
    # site sits at its origin: MuJoCo then reaches Z through its own reading of the fixed joints.
    spec.compiler.fusestatic = False
    # The URDF reader has already dropped <visual> (its discardvisual default); at compile time the
    # same flag would also drop every geom with contype = conaffinity = 0, i.e. all of ours.
    spec.compiler.discardvisual = False
    for mesh in spec.meshes:
        if mesh.file.lower().endswith(".dae"):
            vertices, faces = _collada_triangles(mesh.file)
            mesh.file = ""
            mesh.uservert = vertices.ravel()
            mesh.userface = faces.ravel()
    spec.option.timestep = 0.001
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.gravity = [0.0, 0.0, -9.81]
    spec.visual.global_.offwidth = 640
    spec.visual.global_.offheight = 480
    spec.visual.quality.shadowsize = 2048

    shell = spec.add_material()
    shell.name = "shell"
    shell.rgba = [0.92, 0.93, 0.95, 1.0]
    for geom in spec.geoms:
        geom.contype = 0
        geom.conaffinity = 0
        geom.group = 1
        geom.material = "shell"

    ee_body = spec.body(end_effector)
    if ee_body is None:
        raise ValueError(f"robot description (MuJoCo): expected a link {end_effector!r} for the end-effector")
    site = ee_body.add_site()
    site.name = "tcp"
    site.size = [0.012, 0.0, 0.0]
    site.rgba = [0.9, 0.2, 0.1, 1.0]
    site.group = 3

    joint_names = [j.name for j in spec.joints]
    if tuple(joint_names) != tuple(joints):
        raise ValueError(f"robot description (MuJoCo): expected joints {tuple(joints)}, got {tuple(joint_names)}")
    for joint in spec.joints:  # cancelled by the drivers' velocity loops (module notes)
        joint.damping = np.zeros_like(np.asarray(joint.damping, dtype=float))
        joint.frictionloss = 0.0
        joint.armature = JOINT_ARMATURE  # the motor's rotor through its gearbox (module notes)
    # Gravity compensation on every body that moves: the bodies at or below the first joint's.
    moving = set()
    for joint in spec.joints:
        body = joint.parent
        moving.add(body.name)
    for body in spec.bodies:
        b = body
        while b is not None and b.name != "world":
            if b.name in moving:
                body.gravcomp = 1.0
                break
            b = b.parent

    world = spec.worldbody
    light = world.add_light()
    light.name = "key"
    scale = float(parts.camera_distance) / 2.0
    light.pos = [1.5 * scale, -1.5 * scale, 3.0 * scale]
    light.dir = [-0.5, 0.5, -1.0]
    light.diffuse = [0.8, 0.8, 0.8]
    light.castshadow = True
    sky = spec.add_texture()
    sky.name = "sky"
    sky.type = mujoco.mjtTexture.mjTEXTURE_SKYBOX
    sky.builtin = mujoco.mjtBuiltin.mjBUILTIN_GRADIENT
    sky.rgb1 = [0.62, 0.72, 0.82]
    sky.rgb2 = [0.16, 0.2, 0.28]
    sky.width = sky.height = 256
    grid = spec.add_texture()
    grid.name = "grid"
    grid.type = mujoco.mjtTexture.mjTEXTURE_2D
    grid.builtin = mujoco.mjtBuiltin.mjBUILTIN_CHECKER
    grid.rgb1 = [0.82, 0.84, 0.86]
    grid.rgb2 = [0.72, 0.74, 0.77]
    grid.width = grid.height = 256
    floor_mat = spec.add_material()
    floor_mat.name = "floor"
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "grid"
    floor_mat.texrepeat = [8.0, 8.0]
    floor_mat.reflectance = 0.05
    floor = world.add_geom()
    floor.name = "floor"
    floor.type = mujoco.mjtGeom.mjGEOM_PLANE
    floor.size = [3.0 * scale, 3.0 * scale, 0.05]
    floor.material = "floor"
    floor.contype = 0
    floor.conaffinity = 0
    floor.group = 0
    # The PA-10's camera direction (pa10.xml), framed on this arm.
    direction = np.array([0.687, -0.639, 0.346]) * float(parts.camera_distance)
    camera = world.add_camera()
    camera.name = "front"
    target = np.asarray(parts.camera_target, dtype=float)
    camera.pos = (target + direction).tolist()
    camera.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    camera.alt.xyaxes = _camera_axes(direction)
    camera.fovy = 45.0

    key = spec.add_key()
    key.name = "home"
    key.qpos = list(map(float, parts.q_home))

    # Servo gains from the joint-space inertia at the home posture (no servo yet: a first compile).
    model = spec.compile()
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(parts.q_home, dtype=float)
    mujoco.mj_forward(model, data)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    for i, name in enumerate(joints):
        act = spec.add_actuator()
        act.name = name
        act.target = name
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        kv = max(float(mass[i, i]) / _SERVO_TIME_CONSTANT, _MIN_SERVO_GAIN)
        act.set_to_velocity(kv=kv)
        vmax = float(parts.velocity_limit[i])
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-vmax, vmax]
        effort = float(parts.effort_limit[i])
        if effort > 0 and math.isfinite(effort):
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-effort, effort]
    return spec.compile()
