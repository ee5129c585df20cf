"""Arms in the live system (issue 18): ``--arm`` and ``[robot] arm`` on real services over real Zenoh.

The simulator builds the chosen arm's MuJoCo model and announces it on ``robot/info``; the
controller builds that arm's eq. (25) controller and refuses to command a robot of another arm;
``neurogaze up --arm`` runs a whole session on the arm and the arm is in the session's report, its
MCAP file and the catalog; the live view draws the arm the robot announces (or ``--arm``'s).
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from shared import keys, messages
from shared.robot.arms import ARMS
from shared.service import Service, load_config, query_health, wait_for_services
from tests.helpers import free_port
from tests.integration.test_live import _Bus

ROOT = Path(__file__).resolve().parents[2]
NEUROGAZE = str(Path(sys.executable).with_name("neurogaze"))


def _config_file(path: Path, arm: str) -> Path:
    path.write_text(f'[robot]\narm = "{arm}"\n')
    return path


class _Watcher:
    """The test's own Zenoh session: the robot's announcements and the joint commands, as they come."""

    def __init__(self, svc: Service) -> None:
        self.cond = threading.Condition()
        self.infos: list = []
        self.commands: list = []
        svc.subscribe(keys.robot_info(svc.site), messages.RobotInfo, self._on(self.infos))
        svc.subscribe(keys.robot_command(svc.site), messages.JointCommand, self._on(self.commands))

    def _on(self, into: list):
        def handler(msg) -> None:
            with self.cond:
                into.append(msg)
                self.cond.notify_all()
        return handler

    def wait(self, predicate, timeout: float = 60.0) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout=timeout)


def _counters(svc: Service, name: str) -> dict[str, float]:
    return {c.name: c.value for c in query_health(svc.session, svc.site, name).counters}


@pytest.mark.parametrize("arm", ["so101", "ur5"])
def test_simulator_and_controller_run_the_configured_arm_and_the_flag_wins(tmp_path, arm):
    # The simulator takes the arm from [robot] arm of its file; the controller's file says panda,
    # and its --arm, which wins, says the same arm as the simulator's.
    spec = ARMS[arm]
    bus = _Bus(tmp_path)
    try:
        bus.start("simulator", None, "--config", str(_config_file(tmp_path / "sim.toml", arm)))
        bus.start("controller", None, "--config", str(_config_file(tmp_path / "ctl.toml", "panda")), "--arm", arm)
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [bus.endpoint]}, environ={})
        with Service("tester", config) as svc:
            watcher = _Watcher(svc)
            positions = svc.publisher(keys.decoder_position(svc.site), messages.DecodedPosition)
            svc.ready()
            wait_for_services(svc.session, svc.site, ["simulator", "controller"], timeout=60)
            assert watcher.wait(lambda: watcher.infos), "the simulator announced no arm"
            info = watcher.infos[-1]
            assert info.arm == arm and tuple(info.joint_names) == spec.joints and info.n_task == spec.n_task
            # Decoded positions in the person's frame: the controller tracks them on this arm.
            for k in range(200):
                pos = messages.DecodedPosition(x_m=0.3, y_m=0.1 + 0.0005 * k, z_m=0.0, model_version="m")
                pos.header.sample_index, pos.header.acq_time_ns = k, time.time_ns()
                positions.put(pos)
                if k % 20 == 0:
                    assert watcher.wait(lambda: len(watcher.commands) > k // 20, 30)  # paced by the controller
            assert watcher.wait(lambda: any(not c.stop for c in watcher.commands), 30), "never tracking"
            tracking = [c for c in watcher.commands if not c.stop]
            assert all(len(c.velocity_rad_s) == len(spec.joints) for c in watcher.commands)
            assert any(max(abs(v) for v in c.velocity_rad_s) > 1e-3 for c in tracking)
            ctl, sim = _counters(svc, "controller"), _counters(svc, "simulator")
            sim_health = query_health(svc.session, svc.site, "simulator")
    finally:
        codes = bus.stop()
    assert all(c == 0 for c in codes.values()), codes
    assert "arm_mismatch" not in ctl and "bad_joint_states" not in ctl, ctl
    assert "bad_commands" not in sim, sim
    received = {s.key: s.messages for s in sim_health.streams if s.direction == messages.Direction.SUBSCRIBED}
    assert received[keys.robot_command("lab1")] > 100
    for name in ("simulator", "controller"):
        log = [json.loads(line) for line in (tmp_path / f"{name}.log").read_text().splitlines() if line.startswith("{")]
        assert [e["arm"] for e in log if e.get("event") == "arm"] == [arm], name


def test_controller_refuses_a_robot_of_another_arm_with_the_same_joint_count(tmp_path):
    # The Panda has seven joints, as the PA-10: only the announcement tells them apart.
    bus = _Bus(tmp_path)
    try:
        bus.start("simulator", None, "--arm", "panda")
        bus.start("controller")  # [robot] arm of the defaults: pa10
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [bus.endpoint]}, environ={})
        with Service("tester", config) as svc:
            watcher = _Watcher(svc)
            svc.ready()
            wait_for_services(svc.session, svc.site, ["simulator", "controller"], timeout=60)
            # Each announcement the test sees, the controller has seen too (or will, a few ms later):
            # ask its health after each until it counts the refusals.
            ctl: dict[str, float] = {}
            for n in range(1, 40):
                assert watcher.wait(lambda: len(watcher.infos) >= n, 30), "the simulator announced no arm"
                ctl = _counters(svc, "controller")
                if ctl.get("arm_mismatch", 0) > 100:
                    break
            sim = query_health(svc.session, svc.site, "simulator")
            seen_commands = len(watcher.commands)
    finally:
        codes = bus.stop()
    assert all(c == 0 for c in codes.values()), codes
    assert ctl.get("arm_mismatch", 0) > 100, ctl
    assert seen_commands == 0
    received = {s.key: s.messages for s in sim.streams if s.direction == messages.Direction.SUBSCRIBED}
    assert received.get(keys.robot_command("lab1"), 0) == 0
    errors = [json.loads(line) for line in (tmp_path / "controller.log").read_text().splitlines()
              if '"not commanding' in line]
    assert errors and "announces arm 'panda'" in errors[0]["reason"] and "'pa10'" in errors[0]["reason"], errors[:1]
    assert "--arm" in errors[0]["reason"]


@pytest.mark.parametrize("how, where", [
    ("file", "[robot] arm (from {file})"),
    ("env", "[robot] arm (from env NEUROGAZE_ROBOT_ARM)"),
    ("set", "[robot] arm (from command line)"),
])
@pytest.mark.parametrize("service", ["simulator", "controller"])
def test_an_unknown_arm_in_the_configuration_is_refused_naming_where_it_came_from(tmp_path, service, how, where):
    cmd = [sys.executable, "-m", f"services.{service}", "--mode", "peer", "--set", "zenoh.multicast_scouting=off"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("NEUROGAZE_")}
    file = _config_file(tmp_path / "bad.toml", "kuka")
    if how == "file":
        cmd += ["--config", str(file)]
    elif how == "env":
        env["NEUROGAZE_ROBOT_ARM"] = "kuka"
    else:
        cmd += ["--set", "robot.arm=kuka"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=env, cwd=ROOT)
    assert r.returncode == 2, r.stderr
    expected = where.format(file=file)
    assert r.stderr.strip() == (f"{service}: error: {expected}: expected one of pa10, panda, xarm7, ur5, jaco, so101, "
                                "got 'kuka'"), r.stderr


@pytest.mark.parametrize("service", ["simulator", "controller", "liveview"])
def test_an_unknown_arm_flag_is_refused_listing_the_arms(service):
    r = subprocess.run([sys.executable, "-m", f"services.{service}", "--arm", "kuka"], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 2
    assert "--arm: invalid choice: 'kuka'" in r.stderr and "so101" in r.stderr and "Traceback" not in r.stderr


def test_up_with_another_arm_records_it_in_the_report_the_file_and_the_catalog(tmp_path):
    from storage.mcap_reader import read_summary

    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    model_file = tmp_path / "model.json"  # fitted offline (tests/integration/test_drift_checks.py): no calibration
    subprocess.run([sys.executable, "-m", "tests.integration.test_drift_checks", str(model_file)], env=env,
                   cwd=ROOT, check=True, timeout=300)
    lake = tmp_path / "lake"
    r = subprocess.run([NEUROGAZE, "up", "--arm", "panda", "--model", str(model_file), "--test-seconds", "6", "--json",
                        "--timeout", "60", "--keep-logs", str(tmp_path), "--lake", str(lake), "--realtime-priority", "0"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["arm"] == "panda" and out["session"]["arm"] == "panda"
    assert ", arm panda" in r.stdout
    assert all(code == 0 for code in out["exit_codes"].values()), out["exit_codes"]
    assert out["streams"]["robot/command"]["received"] > 1000 and out["session"]["test"]["samples"] == 6 * 500
    for name in ("controller", "simulator"):
        log = [json.loads(line) for line in (tmp_path / f"{name}.log").read_text().splitlines() if line.startswith("{")]
        assert [e["arm"] for e in log if e.get("event") == "arm"] == ["panda"], name
    # The MCAP file: the session record names the arm, the robot's announcements are a channel of
    # it, the session's own configuration says it too.
    rec = out["recording"]
    summary = read_summary(lake / rec["path"])
    [session] = [m.data for m in summary.metadata if m.name == "session"][-1:]
    assert session["arm"] == "panda"
    channels = {c.topic: c for c in summary.channels}
    assert channels["/robot/info"].messages >= 6 * 4 and channels["/robot/info"].message_type == "neurogaze.v1.RobotInfo"
    [config] = [m.data for m in summary.metadata if m.name == "configuration"][-1:]
    assert json.loads(config["session"])["arm"] == "panda"
    # The session's report, made by the recorder from the file alone, names the arm.
    assert '<td class="k">arm</td><td style="text-align:left">panda</td>' in (lake / rec["report"]).read_text()
    # The catalog (its owner has exited: the file opens here).
    q = subprocess.run([NEUROGAZE, "lake", "sql", "--lake", str(lake), "--via", "local", "--format", "json",
                        "SELECT s.session_id, s.arm, r.arm AS recording_arm FROM sessions s JOIN recordings r USING (session_id)"],
                       capture_output=True, text=True, timeout=60)
    assert q.returncode == 0, q.stderr
    assert json.loads(q.stdout) == [{"session_id": out["session"]["session_id"], "arm": "panda", "recording_arm": "panda"}]


def test_a_session_asking_for_an_arm_refuses_a_robot_of_another(tmp_path):
    # `up --arm ur5` finding a simulator of another arm on its bus: the session names both and stops.
    bus = _Bus(tmp_path)
    try:
        bus.start("simulator", None, "--arm", "so101")
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [bus.endpoint]}, environ={})
        with Service("tester", config) as svc:
            svc.ready()
            wait_for_services(svc.session, svc.site, ["simulator"], timeout=60)
        import argparse

        from services.session.conductor import SessionError, run_session

        opts = argparse.Namespace(arm="ur5", experiment="I", model=None, drift_check_every=0.0, drift_check_dwell=1.0,
                                  inputs="eeg", timeout=20.0, subject="B")
        with Service("session", config) as svc:
            with pytest.raises(SessionError) as err:
                run_session(svc, opts, wait_for=("simulator",))
    finally:
        codes = bus.stop()
    assert all(c == 0 for c in codes.values()), codes
    assert str(err.value) == ("--arm ur5: the robot announces arm 'so101' (a controller and simulator of another "
                              "arm are running on this bus)")


# --------------------------------------------------------------------------------------- live view

def _scene_class(channel: dict):
    """The protobuf class of the advertised ``foxglove.SceneUpdate`` (from the schema it advertised)."""
    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    for f in fds.file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


@pytest.mark.parametrize("robot, flag", [("so101", None), ("ur5", "ur5")])
def test_liveview_draws_the_arm_of_the_robot(tmp_path, robot, flag):
    from tests.integration.test_liveview import _watch

    ws_port = free_port()
    bus = _Bus(tmp_path)
    try:
        bus.start("simulator", None, "--arm", robot)
        bus.start("liveview", None, "--port", str(ws_port), *(["--arm", flag] if flag else []))
        config = load_config(overrides={"zenoh.mode": "peer", "zenoh.connect": [bus.endpoint]}, environ={})
        with Service("tester", config) as svc:
            watcher = _Watcher(svc)
            svc.ready()
            wait_for_services(svc.session, svc.site, ["simulator", "liveview"], timeout=60)
            assert watcher.wait(lambda: len(watcher.infos) >= 2, 30)  # the live view has had one too
            channels, frames = asyncio.run(_watch(ws_port, seconds=3.0))
    finally:
        codes = bus.stop()
    assert all(c == 0 for c in codes.values()), codes
    scene_cls = _scene_class(channels["/robot/scene"])
    scenes = [scene_cls.FromString(payload) for _, payload in frames["/robot/scene"]]
    assert scenes, sorted(frames)
    n = len(ARMS[robot].joints)
    for scene in scenes[-5:]:
        [entity] = scene.entities
        assert entity.id == robot
        [line] = entity.lines
        assert len(line.points) == n + 2  # base, the n joint origins, the tool
    info = messages.decode(messages.RobotInfo, frames["/robot/info"][-1][1])
    assert info.arm == robot and tuple(info.joint_names) == ARMS[robot].joints
    joints = frames["/robot/joints"]
    assert joints
    log = [json.loads(line) for line in (tmp_path / "liveview.log").read_text().splitlines() if line.startswith("{")]
    drawn = [e["arm"] for e in log if e.get("event") == "drawing arm"]
    assert drawn == ([flag] if flag else ["pa10", robot]), drawn
