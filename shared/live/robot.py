"""Which arm a live service runs with, and how services agree on it (issue 18).

The arm comes from ``[robot] arm`` of the configuration (``--arm NAME`` on the controller, the
simulator, the live view and ``neurogaze up`` overrides it): :func:`configured_arm` checks the
name and loads the arm, refusing an unknown one with a :class:`ConfigError` that says where the
value came from and lists the names.

The simulator (the robot) announces its arm on ``robot/info`` (:func:`robot_info`, at start and
four times a second, as acquisition announces its streams once a second).  Everyone else checks against it:

* the controller refuses to command a robot of another arm (:func:`arm_mismatch` gives the one-line
  reason it logs and counts): eq. (25) of one arm on the joints of another is wrong even when the
  joint counts agree (the PA-10, Panda and xArm7 all have seven);
* the session writes the announced arm into its ``SESSION_START`` detail and its report;
* the recorder files it in the session's metadata record (``arm``), which the catalog indexes as
  ``sessions.arm``;
* the live view draws the announced arm (unless ``--arm`` fixes one).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from shared import messages
from shared.service.config import Config, ConfigError

if TYPE_CHECKING:
    from shared.robot.arms import Arm

__all__ = ["ARM_KEY", "arm_overrides", "check_arm_name", "configured_arm_name", "configured_arm", "robot_info",
           "arm_mismatch", "RobotGate"]

#: The configuration key of the arm.
ARM_KEY = "robot.arm"


def check_arm_name(name: str, where: str = "[robot] arm") -> str:
    """``name`` if it is a registered arm, else a :class:`ConfigError` naming ``where`` and the names."""
    from shared.robot.names import ARM_NAMES

    if name not in ARM_NAMES:
        raise ConfigError(f"{where}: expected one of {', '.join(ARM_NAMES)}, got {name!r}")
    return name


def arm_overrides(args: Any) -> dict[str, Any]:
    """The configuration override of a service's ``--arm`` flag (None: flag absent, the config decides)."""
    return {ARM_KEY: getattr(args, "arm", None)}


def configured_arm_name(config: Config) -> str:
    """The name of ``[robot] arm``, checked (:class:`ConfigError` saying where an unknown one came
    from); loads nothing, so a service can refuse it before it opens a Zenoh session."""
    name = str(config.get(ARM_KEY))
    return check_arm_name(name, f"[robot] arm (from {config.sources.get(ARM_KEY, 'defaults')})")


def configured_arm(config: Config) -> "Arm":
    """The arm of ``[robot] arm``, loaded (:func:`shared.robot.arms.get_arm`).

    Raises
    ------
    ConfigError
        For a name that is not registered (the message says which file, variable or flag gave it),
        or an arm whose libraries are missing (the ``arms`` extra).
    """
    from shared.robot.arms import ArmsExtraMissing, get_arm

    name = configured_arm_name(config)
    where = f"[robot] arm (from {config.sources.get(ARM_KEY, 'defaults')})"
    try:
        return get_arm(name)
    except ArmsExtraMissing as exc:
        raise ConfigError(f"{where} = {name!r}: {exc}") from None


def robot_info(arm: "Arm") -> Any:
    """The :class:`RobotInfo` announcing ``arm`` (header stamps left to the publisher)."""
    msg = messages.RobotInfo(arm=arm.name, title=arm.spec.title, n_task=arm.n_task, description=arm.source,
                             end_effector=arm.end_effector)
    msg.joint_names.extend(arm.joints)
    return msg


def arm_mismatch(info: Any, arm: "Arm") -> str | None:
    """Why a robot announcing ``info`` cannot be driven as ``arm`` (None: it is that arm)."""
    if info.arm == arm.name and list(info.joint_names) == list(arm.joints):
        return None
    if info.arm == arm.name:
        return (f"the robot announces arm {info.arm!r} with joints {', '.join(info.joint_names)}; this "
                f"{arm.name} has {', '.join(arm.joints)} (a different description of the same name)")
    return (f"the robot announces arm {info.arm!r} ({len(info.joint_names)} joints); this service runs "
            f"{arm.name!r} ({arm.n_joints} joints): start both with the same --arm (or [robot] arm)")


class RobotGate:
    """Whether a controller of ``arm`` may command now, from the robot's newest ``RobotInfo`` and
    ``JointState`` (either None when nothing new came since the last look).

    :meth:`update` (``latest_state`` is called, to take the newest joint state, only once the arm
    agrees: a state of another arm's robot stays unread) returns ``""`` with :attr:`q` and :attr:`qdot` set when it may, else the health
    counter that says why not: ``no_robot_info`` (no announcement yet: the PA-10, Panda and xArm7 all
    have seven joints, so a joint state alone does not tell them apart), ``arm_mismatch`` (the newest
    announcement names another arm, :attr:`why` says how), ``bad_joint_states`` (a state of another
    length: the joints are forgotten until a good one comes) or ``no_joint_state``.  :attr:`agreed`
    is True on the update where the announcement turned from refused (or unknown) to this arm.
    """

    def __init__(self, arm: "Arm") -> None:
        self.arm = arm
        self.why: str | None = None  # None: no announcement yet; "": it is this arm; else why not
        self.q: np.ndarray | None = None
        self.qdot: np.ndarray | None = None
        self.agreed = False
        self.why_state = ""  # why the last joint state was refused

    def update(self, info: Any | None, latest_state: Callable[[], Any | None]) -> str:
        self.agreed = False
        if info is not None:
            why = arm_mismatch(info, self.arm) or ""
            self.agreed = not why and why != self.why
            self.why = why
        if self.why is None:
            return "no_robot_info"
        if self.why:
            return "arm_mismatch"
        state = latest_state()
        if state is not None:
            if len(state.position_rad) != self.arm.n_joints:
                self.q = None  # never command from a state of another arm
                self.why_state = (f"a joint state of {len(state.position_rad)} joints arrived; the {self.arm.name} "
                                  f"has {self.arm.n_joints}: start both with the same --arm")
                return "bad_joint_states"
            self.q = np.fromiter(state.position_rad, dtype=np.float64)
            self.qdot = np.fromiter(state.velocity_rad_s, dtype=np.float64)
        return "" if self.q is not None else "no_joint_state"
