"""The MuJoCo simulator: velocity servos, state, gravity compensation, pacing, rendering (issue 4)."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from PIL import Image

from shared.robot.model import Kinematics, load_home_configuration
from shared.robot.simulator import RealTimePacer, Simulator, save_animation, save_png

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def sim() -> Simulator:
    s = Simulator()
    yield s
    s.close()


def test_step_advances_one_control_period_and_reports_the_state(sim):
    state = sim.reset()
    assert state.time == 0.0
    np.testing.assert_allclose(state.q, load_home_configuration())
    assert sim.substeps * sim.model.opt.timestep == pytest.approx(0.002)
    for k in range(1, 11):
        state = sim.step(np.zeros(7))
        assert state.time == pytest.approx(0.002 * k)
    assert state.q.shape == state.qdot.shape == (7,)
    assert state.end_effector.shape == (3,)


def test_end_effector_is_the_forward_kinematics_of_the_reported_q(sim):
    kin = Kinematics()
    sim.reset()
    command = np.array([0.3, -0.2, 0.4, 0.3, 0.5, -0.5, 0.5])
    for _ in range(100):
        state = sim.step(command)
    np.testing.assert_allclose(state.end_effector, kin.forward_kinematics(state.q), atol=1e-12)


def test_velocity_servos_follow_the_command(sim):
    sim.reset()
    command = np.array([0.2, -0.1, 0.3, 0.25, 0.5, -0.4, 0.6])
    for _ in range(100):  # 0.2 s
        state = sim.step(command)
    np.testing.assert_allclose(state.qdot, command, rtol=0.02, atol=1e-3)
    # The state is a copy: stepping on does not change what was returned.
    kept = state.q.copy()
    sim.step(command)
    np.testing.assert_array_equal(state.q, kept)


def test_commands_beyond_the_servo_range_are_clamped(sim):
    sim.reset()
    for _ in range(150):
        state = sim.step(np.full(7, 10.0))
    # ctrlrange +-1 rad/s: the joints run at the limit, not at 10 rad/s (the coupled links add <1%).
    np.testing.assert_allclose(state.qdot, 1.0, atol=0.01)


def test_gravity_compensation_holds_the_arm_and_without_it_the_arm_sags():
    held = Simulator()
    sagging = Simulator(gravity_compensation=False)
    for _ in range(500):  # 1 s of zero velocity commands
        s_held = held.step(np.zeros(7))
        s_sag = sagging.step(np.zeros(7))
    home = load_home_configuration()
    assert np.abs(s_held.q - home).max() < 1e-6
    assert np.abs(s_sag.q - home).max() > 1e-3


def test_bad_commands_and_settings_are_refused(sim):
    sim.reset()
    with pytest.raises(ValueError, match="7 joint velocities"):
        sim.step(np.zeros(3))
    with pytest.raises(ValueError, match="finite"):
        sim.step(np.array([np.nan, 0, 0, 0, 0, 0, 0]))
    assert np.all(sim.data.ctrl == 0.0)  # the NaN never reached an actuator
    with pytest.raises(ValueError, match="multiple of the physics timestep"):
        Simulator(control_period=0.0015)
    with pytest.raises(ValueError, match="inside the joint limits"):
        Simulator(q0=np.full(7, 10.0))


def test_faster_control_rates_are_multiples_of_the_physics_step():
    fast = Simulator(control_period=0.001)
    assert fast.substeps == 1
    assert fast.step(np.zeros(7)).time == pytest.approx(0.001)


def test_pacer_never_returns_before_its_deadline():
    pacer = RealTimePacer(0.002)
    start = time.perf_counter()
    lateness = [pacer.wait() for _ in range(26)]
    elapsed = time.perf_counter() - start
    assert all(late >= 0.0 for late in lateness)
    assert elapsed >= 25 * 0.002  # 25 full periods after the first call
    with pytest.raises(ValueError, match="positive"):
        RealTimePacer(0.0)


def test_offscreen_render_writes_a_real_png(tmp_path, sim):
    sim.reset()
    path_points = sim.state().end_effector + np.array([[0, 0, 0], [0, -0.1, 0], [0, -0.1, 0.1]])
    frame = sim.render(paths=[(path_points, (1.0, 0.0, 0.0, 1.0))])
    assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
    out = save_png(tmp_path / "frame.png", frame)
    data = out.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    image = np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    np.testing.assert_array_equal(image, frame)
    # Not blank: many distinct colours, and the arm (light grey/blue) differs from the background.
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 200
    assert image.std() > 20
    # The red path was drawn into the scene.
    red = (image[..., 0] > 180) & (image[..., 1] < 80) & (image[..., 2] < 80)
    assert red.sum() > 20


def test_animation_is_written(tmp_path, sim):
    sim.reset()
    frames = []
    for _ in range(3):
        for _ in range(10):
            sim.step(np.array([0.5, 0, 0, 0, 0, 0, 0]))
        frames.append(sim.render(width=160, height=120))
    gif = save_animation(tmp_path / "run.gif", frames, fps=25)
    with Image.open(gif) as img:
        assert img.format == "GIF" and img.n_frames == 3
    assert not np.array_equal(frames[0], frames[-1])  # the arm moved between frames
    with pytest.raises(ValueError, match=r"\.gif or \.png"):
        save_animation(tmp_path / "run.mp4", frames)


# ---------------------------------------------------------------- every registered arm (issue 18)
from shared.robot.arms import ARM_NAMES, get_arm  # noqa: E402


@pytest.fixture(scope="module", params=ARM_NAMES)
def arm_sim(request):
    arm = get_arm(request.param)
    s = Simulator(arm=arm)
    yield arm, s
    s.close()


def test_every_arm_steps_reports_and_its_servos_follow(arm_sim):
    arm, sim = arm_sim
    state = sim.reset()
    n = arm.n_joints
    np.testing.assert_allclose(state.q, arm.q_ref)
    assert sim.nu == n and sim.substeps * sim.model.opt.timestep == pytest.approx(0.002)
    command = 0.3 * arm.limits.velocity * np.where(np.arange(n) % 2 == 0, 1.0, -1.0)
    for _ in range(100):  # 0.2 s
        state = sim.step(command)
    np.testing.assert_allclose(state.qdot, command, rtol=0.03, atol=1e-3)
    np.testing.assert_allclose(state.end_effector, arm.kinematics().forward_kinematics(state.q), atol=1e-12)
    with pytest.raises(ValueError, match=f"{n} joint velocities"):
        sim.step(np.zeros(n + 1))


def test_every_arm_is_held_by_gravity_compensation(arm_sim):
    arm, sim = arm_sim
    sim.reset()
    for _ in range(500):  # 1 s of zero velocity commands
        state = sim.step(np.zeros(arm.n_joints))
    assert np.abs(state.q - arm.q_ref).max() < 1e-5
    sagging = Simulator(arm=arm, gravity_compensation=False)
    for _ in range(500):
        s_sag = sagging.step(np.zeros(arm.n_joints))
    assert np.abs(s_sag.q - arm.q_ref).max() > np.abs(state.q - arm.q_ref).max()


def test_every_joint_of_every_arm_follows_a_command_of_its_own(arm_sim):
    """One joint commanded, the others held, each joint and sign in turn, the command ramped at the
    arm's acceleration limit (as the controller's are) to half its velocity limit: every servo does
    what it is told.  Without the motors' rotor inertia (JOINT_ARMATURE) the xArm7's joints 1 and
    3, coaxial at home, fought through a mode of almost no inertia: -1.5 rad/s asked of joint 1 left
    it at +2.9, and live sessions swung the arm about its base."""
    arm, sim = arm_sim
    n, period = arm.n_joints, sim.control_period
    for j in range(n):
        for sign in (-1.0, 1.0):
            start = sim.reset()
            top = sign * 0.5 * arm.limits.velocity[j]
            rate = sign * arm.limits.acceleration[j] * period
            command, travel = np.zeros(n), 0.0
            for _ in range(100):  # 0.2 s
                command[j] = max(top, command[j] + rate) if sign < 0 else min(top, command[j] + rate)
                state = sim.step(command)
                travel += command[j] * period
            where = f"{arm.name} joint {j} toward {top:+.2f} rad/s"
            np.testing.assert_allclose(state.qdot, command, atol=5e-3, err_msg=where)
            moved = state.q - start.q
            assert abs(moved[j] - travel) < 0.05 * abs(travel), f"{where}: moved {moved[j]:.4f} rad of {travel:.4f}"
            others = np.abs(np.delete(moved, j)).max()
            assert others < 0.03 * abs(travel), f"{where}: the other joints moved up to {others:.4f} rad"
