"""`echogui exam` runs a whole examination headless (no display), through the wizard's own
steps, and the app opens the session it wrote offline."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from echogui.workflow.steps import StepState

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900), pytest.mark.xdist_group("live_world")]
SRC = Path(__file__).resolve().parents[2] / "src"


def test_exam_on_the_simulated_world_writes_a_session_the_app_opens(window, qtbot, tmp_path):
    out = tmp_path / "exam"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "QT_QPA_PLATFORM")}
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    # 5 LiDAR revolutions a calibration pose instead of 10, as the GUI flow test does
    r = subprocess.run([sys.executable, "-m", "echogui", "exam", "--profile", "simulated", "-o", str(out),
                        "--revolutions", "5"], env=env, capture_output=True, text=True, timeout=840)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "at the pre-contact pose" in r.stdout
    stages = r.stderr.splitlines()
    for stage in ("echogui exam: starting the simulated world", "echogui exam: recording pose 20/20",
                  "echogui exam: solving", "echogui exam: sweep 2/2", "echogui exam: reconstructing",
                  "echogui exam: registration", "echogui exam: arrived"):
        assert stage in stages, (stage, stages[-10:])
    manifest = json.loads((out / "session.json").read_text())
    assert manifest["files"]["sweeps"]["complete"] is True
    assert {"calibration_capture", "calibration", "sweeps", "raw_cloud", "clean_cloud", "pose"} <= set(manifest["files"])
    assert any("pre-contact" in e["message"] for e in manifest["events"])
    assert "Qt" not in r.stderr and "Traceback" not in r.stderr
    pose = json.loads((out / "pose.json").read_text())
    assert pose["converged"] and pose["registration_info"]["atlas_excluded"] == ["male_stocky"]
    assert manifest["files"]["pose"]["params"]["exclude_subject"] == "male_stocky"

    assert window.open_session(out)
    c, wz = window.controller, window.wizard
    assert c.offline and c.calibration is not None and c.sweeps_complete
    assert c.calibration.overall_rms_m < 0.005
    assert len(c.raw_cloud.points) > 5000
    assert np.allclose(c.pose["probe_point_m"], pose["probe_point_m"])
    for step in ("calibrate", "sweeps", "estimate"):
        assert wz.state(step) == StepState.DONE, step
    assert wz.current_step == "review" and "p_S" in window.pages["review"].pose_label.text()
    assert window.viewport.has_layer("raw") and window.viewport.has_layer("probe")
