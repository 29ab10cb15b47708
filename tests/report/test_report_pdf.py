"""`echogui session report`: the examination report, checked as a PDF viewer shows it (its pages
rendered to images by PDFium, and their text)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from echogui.cli import main
from echogui.core.calibration import CalibrationParams, calibrate
from echogui.core.reconstruction import ReconstructionParams, reconstruct
from echogui.core.session import Session
from echogui.devices.sim.capture import SimOptions, simulate_calibration, simulate_sweeps
from echogui.report.content import collect
from echogui.workflow.manual import manual_pose
from pdf_pages import near_colour, pages, region


@pytest.fixture(scope="module")
def simulated():
    """The offline simulator's captures (one set for every test here)."""
    cal_capture, _ = simulate_calibration(SimOptions())
    sweeps, truth = simulate_sweeps(SimOptions())
    result = calibrate(cal_capture, CalibrationParams())
    cloud = reconstruct(sweeps, np.asarray(result.T_C_L), ReconstructionParams())
    return cal_capture, result, sweeps, cloud, np.asarray(truth["pmi_B"], float)


def offline_session(parent, simulated, name="Jane-Doe", pose=True, manual=False):
    cal_capture, result, sweeps, cloud, pmi = simulated
    s = Session.create(parent, name=name)  # a name an operator might type: never in the report
    s.save_calibration_capture(cal_capture)
    s.save_calibration(result)
    s.save_sweep_capture(sweeps, complete=True)
    s.save_raw_cloud(cloud)
    if pose:
        est = manual_pose(cloud.points, pmi)  # p_S at the true PMI, made as the estimate makes it
        est.update(method="ours", template="male", scale=1.02, fitness=0.93, inlier_rmse_m=0.0031,
                   uncertainty_m=0.0042, registration_info={"best_atlas": "male_average"},
                   timings_s={"preprocess_s": 1.25, "registration_s": 2.5})
        est.pop("manual")
        s.save_pose(manual_pose(cloud.points, pmi + [0.01, 0.0, 0.0], replaced=est) if manual else est)
    return s


def report(tmp_path, session, capsys, *extra) -> list:
    out = tmp_path / "REPORT.pdf"
    assert main(["session", "report", str(session.path), "-o", str(out), *extra]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert out.read_bytes()[:5] == b"%PDF-"
    return pages(out)


def test_the_report_holds_every_item(tmp_path, simulated, capsys):
    s = offline_session(tmp_path, simulated)
    (t1, p1), (t2, p2) = report(tmp_path, s, capsys)
    text = t1 + t2
    content = collect(s.path)
    # identifiers without the patient
    assert content.exam_id in t1 and content.exam_id.startswith("EX-")
    assert "Jane" not in text and s.path.name not in text
    assert content.date_utc in t1 and "UTC" in content.date_utc
    # the pose, its uncertainty and method
    p = 1000 * np.asarray(json.loads((s.path / "pose.json").read_text())["probe_point_m"])
    assert f"x {p[0]:.1f} y {p[1]:.1f} z {p[2]:.1f} mm" in t1
    assert "4.2 mm (1 sigma, along the skin)" in t1
    assert "ours: best atlas male_average" in t1 and "converged" in t1 and "MANUAL" not in t1
    # the calibration: RMS, sigma, age, per-pose bars
    cal = simulated[1]
    assert f"{1000 * cal.overall_rms_m:.2f} mm over {cal.n_poses_used} poses" in t2
    assert "sigma translation" in t2 and "sigma rotation" in t2 and "made in this examination" in t2
    assert "per-pose RMS" in t2 and "residuals" in t2
    # coverage and timings
    assert "Coverage of the chest" in t2 and "left chest" in t2 and "within 4 cm of p_S" in t2
    assert content.coverage.left > 0.5 and content.coverage.near_target == pytest.approx(1.0)
    assert "Timings" in t2 and "estimate: registration" in t2 and "2.50 s" in t2

    # as a viewer shows it: the 3D snapshot (scan points in blue, the arm in grey), the bars
    snap = region(p1, 0.05, 0.95, 0.45, 0.95)
    assert (snap.min(axis=-1) < 245).mean() > 0.15  # a picture, not a blank box
    assert near_colour(snap, "#5c7cfa", 45).sum() > 500  # the scan
    assert near_colour(snap, "#9aa5b1", 20).sum() > 5000  # the bed
    bars = region(p2, 0.08, 0.52, 0.22, 0.42)
    assert near_colour(bars, "#1c7ed6", 30).sum() > 2000  # the per-pose RMS bars
    cover_map = region(p2, 0.08, 0.62, 0.55, 0.82)
    assert near_colour(cover_map, "#a5d8ff", 12).sum() > 5000  # scanned cells


def test_the_report_says_what_the_sweeps_were_planned_over(tmp_path, simulated, capsys):
    from echogui.core.planning import DEFAULT_LAYOUT, chest_region
    from echogui.workflow.sweeps import SWEEPS_PLANNED, FoundChest, plan_record

    s = offline_session(tmp_path, simulated)
    assert collect(s.path).sweeps_over == "not recorded"  # a session from before the event
    look = {"found": True, "reason": "", "robot_s": 4.13, "points": 900}
    s.save_first_look(simulated[2], look)
    info = {"length_m": 0.262, "clavicle_P_m": 0.121, "xiphoid_P_m": -0.028, "top_raised_m": 0.0}
    s.log_event(SWEEPS_PLANNED, **plan_record(FoundChest(chest_region(DEFAULT_LAYOUT), info)))
    _, (t2, _) = report(tmp_path, s, capsys, "--no-snapshot")
    assert ("sweeps over the chest the first look found, 262 mm long (clavicles at 12 cm, xiphoid at -3 cm "
            "along the bed); the look: one pass, 4.1 s of robot time") in t2
    # a previous examination is never named (its folder may carry the patient's name)
    prev = dict(info, session="Doe-John-2026-12-01", atlas="male_average")
    s.log_event(SWEEPS_PLANNED, **plan_record(FoundChest(chest_region(DEFAULT_LAYOUT), prev)))
    assert collect(s.path).sweeps_over == "the chest a previous examination of this patient found, 262 mm long"
    assert "Doe" not in json.dumps(s.manifest["events"][-1])
    # the first look found nothing: the envelope, and why
    s.save_first_look(simulated[2], dict(look, found=False, reason="no trunk wider than 20 cm"))
    s.log_event(SWEEPS_PLANNED, **plan_record(None))
    assert collect(s.path).sweeps_over == ("the layout's chest envelope (the default); a first look: one pass, "
                                           "4.1 s of robot time, found nothing plausible: no trunk wider than 20 cm")


def test_a_manual_pose_is_labelled_and_its_uncertainty_is_not_available(tmp_path, simulated, capsys):
    s = offline_session(tmp_path, simulated, manual=True)
    (t1, p1), _ = report(tmp_path, s, capsys, "--no-snapshot")
    assert "MANUAL: the target was picked by the operator on the scan" in t1
    assert "replaces the ours estimate (converged)" in t1
    assert "p_S uncertainty" in t1 and "not available" in t1
    assert "3D snapshot not available" in t1
    assert near_colour(region(p1, 0.0, 1.0, 0.15, 0.35), "#e8590c", 40).sum() > 200  # the orange label


def test_a_session_without_a_pose_still_has_its_report(tmp_path, simulated, capsys):
    s = offline_session(tmp_path, simulated, pose=False)
    (t1, _), (t2, _) = report(tmp_path, s, capsys)
    assert "No pose in this session." in t1
    assert "left chest" in t2 and "within 4 cm of p_S" in t2 and "no pose" in t2


def test_a_session_with_only_a_calibration(tmp_path, simulated, capsys):
    s = Session.create(tmp_path, name="cal-only")
    s.save_calibration(simulated[1])
    (t1, _), (t2, _) = report(tmp_path, s, capsys)
    assert "No pose in this session." in t1 and "No scan in this session." in t1 + t2
    assert "overall RMS" in t2
    # no capture in the session: a calibration reused from another one, however recent
    assert "reused" in t2 and "made in this examination" not in t2


@pytest.mark.parametrize("damage, words", [
    ("missing", "no such session folder"),
    ("not-json", "session.json"),
    ("checksum", "checksum"),
    ("not-pdf", "PDF"),
])
def test_bad_sessions_are_one_line_and_status_2(damage, words, tmp_path, simulated, capsys):
    s = offline_session(tmp_path, simulated, pose=False)
    out = tmp_path / "REPORT.pdf"
    target = s.path
    if damage == "missing":
        target = tmp_path / "nowhere"
    elif damage == "not-json":
        (s.path / "session.json").write_text("{ not json")
    elif damage == "checksum":
        with open(s.path / "raw.ply", "ab") as f:
            f.write(b"\0")
    elif damage == "not-pdf":
        out = tmp_path / "REPORT.txt"
    assert main(["session", "report", str(target), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not out.exists()
