"""``neurogaze robot track``: the real command line, run as a subprocess (issue 4, item 4)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
KEYS = {"path", "seconds", "rmse_mm", "max_error_mm", "min_joint_margin_rad", "controller_step_us"}


def _neurogaze(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    return subprocess.run(
        [sys.executable, "-m", "services.cli", *args], capture_output=True, text=True, timeout=120, env=env
    )


def test_track_prints_one_json_object_with_the_figures():
    proc = _neurogaze("robot", "track", "--path", "figure8", "--seconds", "2", "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert KEYS <= set(result)
    assert result["path"] == "figure8" and result["seconds"] == 2.0
    assert 0.0 < result["rmse_mm"] < 1.0
    assert result["rmse_mm"] <= result["max_error_mm"] < 2.0
    assert result["min_joint_margin_rad"] > 0.1
    assert set(result["controller_step_us"]) == {"median", "p99"}
    assert 0 < result["controller_step_us"]["median"] <= result["controller_step_us"]["p99"]


def test_track_without_feedforward_and_readable_summary():
    proc = _neurogaze("robot", "track", "--path", "reach", "--seconds", "2", "--no-feedforward")
    assert proc.returncode == 0, proc.stderr
    assert "eq. (25) alone" in proc.stdout and "RMSE" in proc.stdout and "median" in proc.stdout
    assert not proc.stdout.lstrip().startswith("{")


def test_render_writes_a_real_png(tmp_path: Path):
    out = tmp_path / "track.png"
    proc = _neurogaze("robot", "track", "--path", "reach", "--seconds", "1", "--render", str(out), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["render"] == str(out)
    data = out.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    with Image.open(out) as img:
        assert img.size == (640, 480)
        pixels = np.asarray(img.convert("RGB"))
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 200  # not a blank or flat frame
    assert pixels.std() > 20


def test_bad_input_is_one_clear_line_not_a_traceback(tmp_path: Path):
    proc = _neurogaze("robot", "track", "--path", "reach", "--seconds", "0")
    assert proc.returncode == 2
    assert "--seconds: expected a duration" in proc.stderr and "Traceback" not in proc.stderr
    proc = _neurogaze("robot", "track", "--path", "reach", "--seconds", "1", "--render", str(tmp_path / "x.jpg"))
    assert proc.returncode == 2 and "ending in .png" in proc.stderr and "Traceback" not in proc.stderr
    proc = _neurogaze("robot", "track", "--path", "reach", "--seconds", "1", "--render", str(tmp_path / "no" / "x.png"))
    assert proc.returncode == 2 and "existing directory" in proc.stderr
    proc = _neurogaze("robot", "track", "--path", "circle", "--seconds", "1")
    assert proc.returncode == 2 and "invalid choice" in proc.stderr
