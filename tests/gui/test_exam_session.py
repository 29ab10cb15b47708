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
    # 5 LiDAR revolutions at the first calibration pose (then as the noise needs), as the GUI flow test does.
    # A widened patient (right arm 50° abducted, 7.5 cm off-centre, breathing: test_flow.py's),
    # a first look before the sweeps.
    # Its live captures differ run to run (real-time timing) and put the predicted error at
    # 9-11 mm, around the 11 mm bound: either outcome is legitimate and each is checked.
    r = subprocess.run([sys.executable, "-m", "echogui", "exam", "--profile", "simulated", "-o", str(out),
                        "--revolutions", "5", "--population", "tune:8:1", "--first-look"], env=env, capture_output=True,
                       text=True,
                       timeout=840)
    assert r.returncode in (0, 3), r.stderr[-3000:]
    pose = json.loads((out / "pose.json").read_text())
    converged = r.returncode == 0
    assert pose["converged"] is converged and pose["method"] == "ours"
    stages = r.stderr.splitlines()
    assert any(s.startswith("echogui exam: recording pose 7/") for s in stages), stages[:40]
    for stage in ("echogui exam: starting the simulated world",
                  "echogui exam: solving", "echogui exam: sweep 2/2", "echogui exam: reconstructing",
                  "echogui exam: registration"):
        assert stage in stages, (stage, stages[-10:])
    manifest = json.loads((out / "session.json").read_text())
    assert manifest["files"]["sweeps"]["complete"] is True
    assert {"calibration_capture", "calibration", "sweeps", "raw_cloud", "clean_cloud", "pose"} <= set(manifest["files"])
    # the first look before the sweeps (--first-look): its pass, what it found, the sweeps over it
    assert "echogui exam: first look: sweep 1/1" in stages and manifest["files"]["first_look"]["found"] is True
    assert any(s.startswith("echogui exam: Sweeps over the chest") and "first look found" in s for s in stages), stages
    assert {"first_look", "first_look_capture"} <= set(manifest["files"])
    from echogui.report.content import collect

    assert collect(out).sweeps_over.startswith("the chest the first look found, ")  # and the report says so
    assert "Qt" not in r.stderr and "Traceback" not in r.stderr
    from echogui.core.registration.params import OursParams

    bound = OursParams().converged_max_m
    if converged:
        # converged: the prediction is within the bound, and the arm went to the pose
        assert pose["uncertainty_m"] <= bound and pose["reason"] == ""
        assert "at the pre-contact pose" in r.stdout and "echogui exam: arrived" in stages
        assert any("pre-contact" in e["message"] for e in manifest["events"])
    else:
        # not converged: says why, and the arm did not move to it
        assert pose["uncertainty_m"] > bound and "predicted error" in pose["reason"]
        assert "not converged" in r.stderr and "echogui exam: arrived" not in stages
        assert not any("pre-contact" in e["message"] for e in manifest["events"])
    # a population body is in no model: nothing left out
    assert pose["registration_info"]["shape_model"]["excluded"] == []
    assert manifest["files"]["pose"]["params"]["exclude_subject"] is None
    assert "echogui exam: waiting for the estimator to load" not in stages  # warm long before it was needed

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

    # its examination report, made headless (no display: the 3D snapshot by EGL)
    pdf = tmp_path / "REPORT.pdf"
    r = subprocess.run([sys.executable, "-m", "echogui", "session", "report", str(out), "-o", str(pdf)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and r.stdout.strip() == str(pdf), r.stderr[-3000:]
    assert "Traceback" not in r.stderr and "WARN" not in r.stderr, r.stderr[-2000:]
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "report"))
    from pdf_pages import near_colour, pages, region

    (t1, p1), (t2, _p2) = pages(pdf)
    assert "echogui exam (headless), simulated devices" in t1 and "converged" in t1
    assert "step: calibrate" in t2 and "step: sweeps" in t2
    assert ("at the pre-contact pose" in t2) == converged
    assert near_colour(region(p1, 0.05, 0.95, 0.45, 0.95), "#5c7cfa", 45).sum() > 500  # the scan, rendered
