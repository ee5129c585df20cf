"""The arm registry: every arm is data, both libraries load the same description (issue 18)."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET
from importlib import metadata

import mujoco
import numpy as np
import pytest

from shared.robot import description, names
from shared.robot.arms import ARM_NAMES, ARMS, DEFAULT_ARM, Arm, ArmsExtraMissing, get_arm
from shared.robot.model import END_EFFECTOR

ARM_IDS = list(ARM_NAMES)


@pytest.fixture(scope="module", params=ARM_IDS)
def arm(request) -> Arm:
    return get_arm(request.param)


def _random_configurations(arm: Arm, n: int, seed: int) -> np.ndarray:
    lo = np.maximum(arm.limits.lower, -2 * math.pi)
    hi = np.minimum(arm.limits.upper, 2 * math.pi)
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, arm.n_joints))


def test_the_registry_holds_exactly_the_six_names_scripts_depend_on():
    assert ARM_NAMES == ("pa10", "panda", "xarm7", "ur5", "jaco", "so101")
    assert names.ARM_NAMES == ARM_NAMES and names.DEFAULT_ARM == DEFAULT_ARM  # the services' --arm copy
    with pytest.raises(ValueError, match="pa10, panda, xarm7, ur5, jaco, so101"):
        get_arm("kuka")
    assert get_arm() is get_arm("pa10") is get_arm(get_arm("pa10"))  # one cached Arm per name


def test_each_arm_is_data_with_a_description_file(arm):
    spec = ARMS[arm.name]
    assert arm.description_path.is_file()
    assert arm.joints == spec.joints and arm.n_joints == len(spec.joints)
    assert 3 <= arm.n_task <= arm.n_joints and arm.task_joints == spec.joints[: spec.n_task]
    for name in ("lower", "upper", "velocity", "acceleration"):
        assert getattr(arm.limits, name).shape == (arm.n_joints,)
    assert np.all(arm.limits.lower < arm.limits.upper) and np.all(arm.limits.velocity > 0)
    assert np.all(arm.limits.margin(arm.q_ref) > 0.1)  # q_r far from every limit
    if arm.name == "pa10":
        assert arm.source.endswith("shared/robot/pa10.xml") and arm.n_task == 4
        assert arm.task_joints == ("S1", "S2", "S3", "E1")  # the paper's d = 4
    else:
        assert arm.source.startswith("example-robot-data ") and spec.description in arm.source


def test_the_paper_arm_needs_no_extra_and_keeps_its_numbers():
    pa10 = get_arm("pa10")
    assert pa10.reach == 1.0  # shoulder S2 to tool, stretched out (0.45 + 0.48 + 0.07 m)
    np.testing.assert_array_equal(pa10.shoulder, [0.0, 0.0, 0.317])
    np.testing.assert_array_equal(pa10.stretched_configuration, np.zeros(7))
    assert pa10.manipulability_threshold == 0.03 and pa10.max_damping == 0.04
    assert pa10.elbow_down  # the paper's elbow-down formation


@pytest.mark.parametrize("name", [n for n in ARM_IDS if n != "pa10"])
def test_limits_are_read_from_the_urdf(name):
    """Position and velocity limits equal the <limit> elements of the description file."""
    arm = get_arm(name)
    root = ET.parse(arm.description_path).getroot()
    joints = {j.get("name"): j for j in root.iter("joint") if j.get("type")}
    for i, jname in enumerate(arm.joints):
        limit = joints[jname].find("limit")
        assert limit is not None
        assert arm.limits.lower[i] == pytest.approx(float(limit.get("lower")), abs=1e-12)
        assert arm.limits.upper[i] == pytest.approx(float(limit.get("upper")), abs=1e-12)
        assert arm.limits.velocity[i] == pytest.approx(float(limit.get("velocity")), abs=1e-12)
    # No acceleration limit in a URDF: v_max / 0.25 s, the PA-10's ratio (1 rad/s, 4 rad/s^2).
    np.testing.assert_allclose(arm.limits.acceleration, arm.limits.velocity / 0.25)


def test_mujoco_and_pinocchio_load_the_same_chain(arm):
    model = arm.mujoco_model
    kin = arm.kinematics()
    assert model.nq == kin.model.nq == arm.n_joints
    assert tuple(model.joint(i).name for i in range(model.njnt)) == arm.joints
    assert tuple(kin.model.names[1:]) == arm.joints
    np.testing.assert_allclose(model.jnt_range[:, 0], kin.model.lowerPositionLimit, atol=1e-12)
    np.testing.assert_allclose(model.jnt_range[:, 1], kin.model.upperPositionLimit, atol=1e-12)
    np.testing.assert_allclose(model.key("home").qpos, arm.q_ref, atol=1e-12)
    assert model.nu == arm.n_joints
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 1], arm.limits.velocity, atol=1e-12)


def test_forward_kinematics_of_mujoco_and_pinocchio_agree_to_1e9_m(arm):
    """Two parsers of one description: the end-effector (site / frame ``tcp``) in both, 300 postures."""
    model = arm.mujoco_model
    data = mujoco.MjData(model)
    kin = arm.kinematics()
    site = model.site(END_EFFECTOR).id
    worst = 0.0
    for q in _random_configurations(arm, 300, seed=18):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        worst = max(worst, float(np.linalg.norm(data.site_xpos[site] - kin.forward_kinematics(q))))
    assert worst < 1e-9


def test_position_jacobians_of_mujoco_and_pinocchio_agree(arm):
    model = arm.mujoco_model
    data = mujoco.MjData(model)
    kin = arm.kinematics()
    site = model.site(END_EFFECTOR).id
    for q in _random_configurations(arm, 40, seed=19):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        jac = np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jac, None, site)
        np.testing.assert_allclose(kin.position_jacobian(q), jac, atol=1e-9)


def test_reach_is_the_largest_distance_and_its_posture_is_singular(arm):
    kin = arm.kinematics()
    rng = np.random.default_rng(7)
    lo = np.maximum(arm.limits.lower[: arm.n_task], -math.pi)
    hi = np.minimum(arm.limits.upper[: arm.n_task], math.pi)
    sampled = 0.0
    for _ in range(400):
        q = arm.q_ref.copy()
        q[: arm.n_task] = rng.uniform(lo, hi)
        sampled = max(sampled, float(np.linalg.norm(kin.forward_kinematics(q) - arm.shoulder)))
    assert sampled <= arm.reach + 1e-9  # nothing sampled goes farther
    assert sampled > 0.9 * arm.reach
    stretched = arm.stretched_configuration
    assert np.linalg.norm(kin.forward_kinematics(stretched) - arm.shoulder) == pytest.approx(arm.reach, abs=1e-9)
    # At the farthest point the end-effector cannot move radially: J^T of the task joints loses rank.
    jac = kin.position_jacobian(stretched)[:, : arm.n_task]
    assert math.sqrt(max(np.linalg.det(jac @ jac.T), 0.0)) < 1e-3 * arm.manipulability_threshold


def test_the_shoulder_lies_on_the_first_joint_axis(arm):
    # Every registered arm stands on a vertical base yaw axis through its base frame's origin
    # (the SO-101's is offset by 3.9 cm in x).
    c = arm.shoulder
    base_axis_xy = arm.kinematics().joint_positions(arm.q_ref)[0][:2]
    np.testing.assert_allclose(c[:2], base_axis_xy, atol=1e-6)
    assert 0.0 < c[2] < 0.5 * arm.reach


def test_home_sits_inside_the_reach_shell_with_room(arm):
    wmap = arm.workspace_map()
    radius = np.linalg.norm(arm.home_position - arm.shoulder)
    assert wmap.min_radius + 0.04 * arm.reach < radius < wmap.max_radius - 0.03 * arm.reach
    assert arm.home_position[0] > 0.3 * arm.reach  # in front of the arm (+x, as the user's depth)
    assert np.all(arm.box.lower < arm.home_position) and np.all(arm.home_position < arm.box.upper)
    assert arm.box.lower[2] >= 0.1 * arm.reach - 1e-9  # targets stay above the table


def test_damping_scales_with_the_arm_size(arm):
    ratio = arm.reach / get_arm("pa10").reach
    assert arm.manipulability_threshold == pytest.approx(0.03 * ratio**3)
    assert arm.max_damping == pytest.approx(0.04 * ratio)
    # q_r is far from the damped region.
    jac = arm.kinematics().position_jacobian(arm.q_ref)[:, : arm.n_task]
    assert math.sqrt(np.linalg.det(jac @ jac.T)) > 2.0 * arm.manipulability_threshold


def test_the_controller_simulator_and_map_come_from_the_arm(arm):
    ctrl = arm.controller()
    sim = arm.simulator()
    wmap = arm.workspace_map(human_arm_length=0.7)
    assert ctrl.arm is arm and sim.arm is arm
    np.testing.assert_array_equal(ctrl.config.q_ref, arm.q_ref)
    np.testing.assert_allclose(sim.reset().q, arm.q_ref)
    assert wmap.scale == pytest.approx(arm.reach / 0.7)
    np.testing.assert_allclose(wmap.shoulder, arm.shoulder)
    assert ctrl.config.k1.shape == (arm.n_task, arm.n_task)


def test_summary_names_joints_reach_and_source(arm):
    summary = arm.summary()
    assert summary["name"] == arm.name and summary["source"] == arm.source
    assert summary["task_joints"] == list(arm.task_joints)
    assert summary["reach_m"] == pytest.approx(arm.reach, abs=1e-4)
    assert summary["elbow"] == ("down" if arm.name == "pa10" else "up")
    json.dumps(summary)


def test_an_arm_without_the_extra_names_the_extra(monkeypatch):
    real = metadata.distribution

    def missing(name: str):
        if name == "example-robot-data":
            raise metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(description.metadata, "distribution", missing)
    with pytest.raises(ArmsExtraMissing, match=r"pip install 'neurogaze\[arms\]'"):
        Arm(ARMS["panda"])
    Arm(ARMS["pa10"])  # the paper's arm is packaged: no extra needed


def test_the_prepared_urdf_is_what_both_parsers_read():
    arm = get_arm("jaco")
    text = arm.urdf_text
    assert text is not None and "package://" not in text
    root = ET.fromstring(text)
    kinds = {j.get("name"): j.get("type") for j in root.iter("joint") if j.get("type")}
    assert all(kinds[j] == "revolute" for j in arm.joints)  # continuous ones too: one angle each
    assert all(k == "fixed" for name, k in kinds.items() if name not in arm.joints)  # fingers fixed
    with pytest.raises(ValueError, match="missing"):
        description.prepare_urdf(arm.description_path, ["no_such_joint"])


def test_every_arm_renders_and_is_in_the_picture(arm):
    sim = arm.simulator()
    try:
        frame = sim.render(width=320, height=240)
        command = np.zeros(arm.n_joints)
        command[0] = 0.5  # turn the base: the arm moves across the image
        for _ in range(200):
            sim.step(command)
        moved = sim.render(width=320, height=240)
    finally:
        sim.close()
    assert frame.shape == (240, 320, 3)
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 200 and frame.std() > 20
    changed = np.abs(frame.astype(int) - moved.astype(int)).sum(axis=2) > 30
    assert changed.mean() > 0.005  # the arm's geometry was drawn (and moved)


def test_derived_values_are_cached_under_a_key_of_what_they_depend_on(tmp_path, monkeypatch):
    monkeypatch.setenv("NEUROGAZE_CACHE_DIR", str(tmp_path))
    fresh = Arm(ARMS["so101"])
    reach, box = fresh.reach, fresh.box
    files = list((tmp_path / "arms").glob("so101-*.json"))
    assert len(files) == 1
    stored = json.loads(files[0].read_text())
    assert stored["reach"]["reach"] == reach and stored["box"]["lower"] == box.lower.tolist()
    again = Arm(ARMS["so101"])  # a new process would read the file instead of deriving
    assert again.reach == reach
    np.testing.assert_array_equal(again.box.upper, box.upper)
    assert again.box.checked_points == box.checked_points
    files[0].write_text("{not json")  # corrupt: recomputed, not trusted
    assert Arm(ARMS["so101"]).reach == pytest.approx(reach, abs=1e-12)
