"""Which arm the live view draws: the one the robot announces on ``robot/info``, or ``--arm``'s."""

from __future__ import annotations

from typing import Any

__all__ = ["ArmFollower"]


class ArmFollower:
    """Called each tick with the newest ``RobotInfo`` (or None): re-logs it for late clients, and
    switches the drawing when the announced arm changes, unless ``fixed_arm`` was asked for (then a
    different announcement is only logged as a warning).  A name this version cannot draw keeps the
    arm drawn before (counted as ``unknown_arms``, logged)."""

    def __init__(self, view: Any, fixed_arm: str | None, log: Any, stats: Any) -> None:
        self.view, self.fixed_arm, self.log, self.stats = view, fixed_arm, log, stats
        self.announced: str | None = None

    def __call__(self, info: Any | None) -> None:
        if info is None:
            return
        self.view.robot_info(info)  # on /robot/info, as the stream descriptions: for clients that join late
        if info.arm == self.announced:
            return
        self.announced = info.arm
        if self.fixed_arm is not None:
            if info.arm != self.fixed_arm:
                self.log.warning("the robot announces another arm", extra={"arm": self.fixed_arm, "announced": info.arm})
            return
        try:
            self.view.set_arm(info.arm)
        except ValueError as exc:  # a name this version does not know: keep drawing the one before
            self.stats.count("unknown_arms")
            self.log.error("cannot draw the announced arm", extra={"announced": info.arm, "error": str(exc)})
            return
        self.log.info("drawing arm", extra={"arm": info.arm, "fixed": False})
