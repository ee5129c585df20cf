"""Which arm a live service runs with (shared.live.robot, issue 18): the configured name, the
robot's announcement, and the reason a controller gives for refusing another arm's robot."""

from __future__ import annotations

import pytest

from shared import messages
from shared.live.robot import arm_mismatch, configured_arm, configured_arm_name, robot_info
from shared.robot.arms import ARM_NAMES, get_arm
from shared.service.config import ConfigError, load_config


@pytest.mark.parametrize("name", ARM_NAMES)
def test_each_arm_announces_itself_and_agrees_with_itself(name):
    arm = get_arm(name)
    back = messages.decode(messages.RobotInfo, messages.encode(robot_info(arm)), key="neurogaze/lab1/robot/info")
    assert (back.arm, tuple(back.joint_names), back.n_task) == (name, arm.joints, arm.n_task)
    assert back.description == arm.source and back.end_effector == arm.end_effector
    assert arm_mismatch(back, arm) is None


def test_a_robot_of_another_arm_is_named_with_both_joint_counts():
    info = robot_info(get_arm("so101"))
    assert arm_mismatch(info, get_arm("pa10")) == (
        "the robot announces arm 'so101' (5 joints); this service runs 'pa10' (7 joints): start both with the "
        "same --arm (or [robot] arm)")
    renamed = robot_info(get_arm("panda"))
    renamed.arm = "pa10"  # the right name, another description
    assert "a different description of the same name" in arm_mismatch(renamed, get_arm("pa10"))


def test_an_announcement_without_an_arm_or_joints_is_refused_on_the_wire():
    for broken in (messages.RobotInfo(n_task=1), messages.RobotInfo(arm="pa10", n_task=1)):
        with pytest.raises(messages.MessageError, match="RobotInfo: (arm|joint_names) is empty"):
            messages.encode(broken)
    bad = robot_info(get_arm("ur5"))
    bad.n_task = 9
    with pytest.raises(messages.MessageError, match="n_task=9 for 6 joints"):
        messages.encode(bad)


def test_the_configured_arm_defaults_to_the_pa10_and_the_environment_sets_it():
    assert configured_arm(load_config(environ={})) is get_arm("pa10")
    assert configured_arm(load_config(environ={"NEUROGAZE_ROBOT_ARM": "jaco"})) is get_arm("jaco")
    assert configured_arm_name(load_config(overrides={"robot.arm": "ur5"}, environ={})) == "ur5"
    with pytest.raises(ConfigError, match=r"^\[robot\] arm \(from env NEUROGAZE_ROBOT_ARM\): expected one of "
                                          r"pa10, panda, xarm7, ur5, jaco, so101, got 'PA10'$"):
        configured_arm(load_config(environ={"NEUROGAZE_ROBOT_ARM": "PA10"}))
