"""``neurogaze robot arms`` and ``neurogaze robot track --arm``: the arm registry through the command line (issue 18)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from services.cli.robot import ARM_CHOICES
from shared.robot.arms import ARM_NAMES, ARMS, Arm, ArmsExtraMissing


def test_the_command_lines_copy_of_the_arm_names_is_the_registry():
    assert ARM_CHOICES == ARM_NAMES  # kept so --help loads no MuJoCo


def _neurogaze(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run([sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=300, env=env)


def test_robot_arms_lists_every_arm():
    proc = _neurogaze("robot", "arms", "--json")
    assert proc.returncode == 0, proc.stderr
    rows = json.loads(proc.stdout)["arms"]
    assert [r["name"] for r in rows] == list(ARM_NAMES)
    for row in rows:
        assert row["available"] and row["reach_m"] > 0.3 and row["source"]
        assert len(row["task_joints"]) >= 3
    plain = _neurogaze("robot", "arms")
    assert plain.returncode == 0 and all(name in plain.stdout for name in ARM_NAMES)
    assert "S1, S2, S3, E1" in plain.stdout


@pytest.mark.parametrize("name", ["panda", "so101"])
def test_robot_track_on_another_arm_reports_it_and_the_two_libraries_agree(name):
    proc = _neurogaze("robot", "track", "--arm", name, "--path", "figure8", "--seconds", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["arm"] == name
    assert 0.0 <= result["fk_mujoco_pinocchio_m"] < 1e-9
    assert 0.0 < result["rmse_mm"] < 1.0


def test_robot_track_renders_and_animates_the_chosen_arm(tmp_path):
    # The same path on two arms: the frames differ (the SO-101 is a third of the PA-10's size), and
    # the SO-101's frame is what its own simulator draws of its final posture.
    from PIL import Image

    frames = {}
    for name in ("pa10", "so101"):
        png, gif = tmp_path / f"{name}.png", tmp_path / f"{name}.gif"
        proc = _neurogaze("robot", "track", "--arm", name, "--path", "reach", "--seconds", "0.5", "--render", str(png),
                          "--video", str(gif), "--json")
        assert proc.returncode == 0, proc.stderr
        result = json.loads(proc.stdout)
        assert result["arm"] == name and result["render"] == str(png) and result["video"] == str(gif)
        frames[name] = np.asarray(Image.open(png).convert("RGB"), dtype=int)
        with Image.open(gif) as animation:
            assert animation.n_frames >= 10
    assert frames["pa10"].shape == frames["so101"].shape
    differ = np.abs(frames["pa10"] - frames["so101"]).sum(axis=2) > 30
    assert differ.mean() > 0.02, differ.mean()


def test_robot_track_unknown_arm_is_refused():
    proc = _neurogaze("robot", "track", "--arm", "kuka", "--path", "reach", "--seconds", "1")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr and "Traceback" not in proc.stderr


def test_the_command_line_names_the_extra_when_an_arm_is_missing(monkeypatch, capsys):
    import shared.robot.arms as arms_module
    from services.cli import main

    def missing(name=None):
        if name not in (None, "pa10"):
            raise ArmsExtraMissing("arm descriptions: install the optional extra with: pip install 'neurogaze[arms]'")
        return Arm(ARMS["pa10"])

    monkeypatch.setattr(arms_module, "get_arm", missing)
    assert main(["robot", "track", "--arm", "ur5", "--path", "reach", "--seconds", "1"]) == 2
    err = capsys.readouterr().err
    assert "--arm ur5" in err and "neurogaze[arms]" in err and "Traceback" not in err
    assert main(["robot", "arms", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)["arms"]
    assert rows[0]["available"] and not any(r["available"] for r in rows[1:])
    assert all("neurogaze[arms]" in r["reason"] for r in rows[1:])
