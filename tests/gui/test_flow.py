"""The whole bedside flow on the live simulated world, and its fault paths mid-sweep.

The Connect step spawns the real world process (a simulated UR5e controller + an RPLIDAR C1
emulator on a pty) and the app talks to it through the real drivers, in real time. Every
wait is on a condition with a generous timeout (the CI machine may be busy), never a fixed
sleep. Marked slow; CI still runs them. The calibration records 5 LiDAR revolutions a pose
instead of the default 10 for the fixed plan (the fast plan, the default, chooses its own from
the measured noise); sweeps run at 50 mm/s. The defaults are what benchmarks/gui_flow.py
measures.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from echogui.workflow.steps import StepState

# The live-world tests share one xdist worker (--dist loadgroup): two worlds, two apps and
# VTK on 2 cores starve the simulated controller's 500 Hz stream.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(900), pytest.mark.xdist_group("live_world")]

LONG = 240_000  # ms: a capture under heavy load


def _fast(window) -> None:
    s = window.settings
    s.sweep_speed_mm_s = 50.0
    s.calibration_revolutions = 5


def _connect(window, qtbot) -> None:
    c = window.controller
    connect = window.pages["connect"]
    assert connect.connect_button.isEnabled(), connect.state_label.text()
    connect.connect_button.click()
    qtbot.waitUntil(lambda: c.connected or "connect" in c.failures, timeout=90_000)
    assert c.connected, c.failures
    assert c.devices.world.alive()
    qtbot.waitUntil(lambda: getattr(window.status_area.last_snapshot, "robot", None) is not None, timeout=10_000)


def _reuse_calibration(window, tmp_path) -> None:
    """A previous session's calibration, made from the offline simulator's capture."""
    from echogui.core.calibration import CalibrationParams, calibrate, save_calibration
    from echogui.devices.sim.capture import SimOptions, simulate_calibration

    capture, _truth = simulate_calibration(SimOptions())
    path = tmp_path / "previous" / "calibration.json"
    path.parent.mkdir()
    save_calibration(path, calibrate(capture, CalibrationParams()))
    window.settings.last_calibration = str(path)
    window.apply_settings(window.settings)
    wz = window.wizard
    assert wz.go_to("calibrate")
    cal = window.pages["calibrate"]
    assert cal.reuse_button.isEnabled(), cal.last_label.text()
    cal.reuse_button.click()
    assert wz.state("calibrate") == StepState.DONE


def _plan(window, qtbot):
    sw = window.pages["sweeps"]
    assert window.wizard.go_to("sweeps")
    sw.plan_button.click()
    qtbot.waitUntil(lambda: sw.plan is not None or "failed" in sw.verdict.text(), timeout=60_000)
    assert sw.plan is not None, sw.verdict.text()
    assert all(ok for ok, _ in sw.plan.verdicts), sw.verdict.text()
    assert sw.verdict.text().count("approved") == len(sw.plan.paths) == 2
    assert window.viewport.has_layer("paths")
    # the arm's plan before it moves: the transfers to each sweep and the sweeps, all approved
    assert sw.preview is not None and sw.preview.approved, sw.preview
    labels = [p.label for p in sw.preview.paths]
    assert {"sweep 1", "sweep 2", "to sweep 2"} <= set(labels), labels
    assert "plan_ok_lines" in window.viewport.plotter.actors and "With the transfers" in sw.verdict.text()
    assert sw.start_button.isEnabled()
    return sw


def _start_and_wait_mid_sweep(window, qtbot):
    """Start the sweeps and return once live points of the first sweep have been drawn."""
    sw = window.pages["sweeps"]
    sw.start_button.click()
    assert sw.busy and sw.abort_button.isEnabled()
    qtbot.waitUntil(lambda: window.viewport.live_point_count > 500 or not sw.busy, timeout=LONG)
    assert sw.busy, (window.controller.failures, sw.progress_label.text())
    return sw


def test_bedside_flow_to_the_precontact_pose(window, qtbot, tmp_path):
    c, wz, v = window.controller, window.wizard, window.viewport
    window.settings.evaluation_mode = True
    _fast(window)
    c.changed.emit()

    _connect(window, qtbot)
    assert wz.state("calibrate") == StepState.READY
    assert v.has_layer("tcp")

    # Calibrate: the fast plan with real captures (stopped when the sigma meets its target),
    # the solve, the report, accept
    assert wz.next() and wz.current_step == "calibrate"
    cal = window.pages["calibrate"]
    assert not cal.run_button.isEnabled()  # the board must be confirmed first
    cal.board_placed.setChecked(True)
    cal.run_button.click()
    stages = []
    cal._runner.progress.connect(lambda s, f: stages.append(s))
    qtbot.waitUntil(lambda: cal.pending is not None or "calibrate" in c.failures, timeout=LONG)
    assert cal.pending is not None, c.failures
    recorded = len(c.calibration_capture["tcp_poses"])
    assert 7 <= recorded <= 14
    assert any(s.startswith(f"recording pose {recorded}/") for s in stages), stages[-5:]
    assert recorded == 14 or any(s.startswith("sigma target met") for s in stages), stages[-5:]
    assert cal.pending.n_poses_used >= recorded - 1
    assert cal.pending.overall_rms_m < 0.005
    assert np.all(cal.pending.sigma_translation_m < 0.001)
    assert len(cal.plots.ax_rms.patches) == len(cal.pending.per_pose_rms_m) == recorded
    assert len(cal.plots.ax_hist.patches) > 10  # the residual histogram
    assert "Overall RMS" in cal.report.text() and "σ translation" in cal.report.text()
    # the solved extrinsics are close to the world's true mount (nominal + a few mm / degrees)
    from echogui.devices.sim.mount import TRUE_T_C_L

    assert np.linalg.norm(cal.pending.T_C_L[:3, 3] - TRUE_T_C_L[:3, 3]) < 0.003
    cal.accept_button.click()
    assert wz.state("calibrate") == StepState.DONE
    assert c.session.has("calibration") and c.session.has("calibration_capture")

    # Sweeps: the plan with its safety verdict, then the capture with live points
    assert wz.next() and wz.current_step == "sweeps"
    sw = _plan(window, qtbot)
    sw.start_button.click()
    qtbot.waitUntil(lambda: (c.raw_cloud is not None and not sw.busy) or "sweeps" in c.failures, timeout=LONG)
    assert c.raw_cloud is not None, c.failures
    assert c.sweeps_complete, sw.progress_label.text()
    assert len(c.raw_cloud.points) > 5000
    assert v.live_point_count > 5000
    assert "Sweeps complete" in sw.progress_label.text()
    manifest = json.loads((c.session.path / "session.json").read_text())
    assert manifest["files"]["sweeps"]["complete"] is True
    # what they were planned over, for the report: no first look, no previous examination
    assert [e["basis"] for e in manifest["events"] if e["message"] == "sweeps planned"] == ["chest envelope"]

    # Marker: a simulated click on the raw cloud picks one of its points
    assert wz.next() and wz.current_step == "marker"
    v.plotter.view_xy()
    v.render_immediately()
    target = v._pick_points[np.argmax(v._pick_points[:, 2])]
    with qtbot.waitSignal(v.point_picked, timeout=5000):
        v.pick_at_display(*v.world_to_display(target))
    assert c.marker is not None
    assert np.min(np.linalg.norm(c.raw_cloud.points - c.marker, axis=1)) < 1e-6
    assert c.session.has("marker")

    # Estimate: in its worker process, with progress per stage
    assert wz.next() and wz.current_step == "estimate"
    est = window.pages["estimate"]
    est.run_button.click()
    qtbot.waitUntil(lambda: (c.pose is not None and not est.busy) or "estimate" in c.failures, timeout=LONG)
    assert c.pose is not None, c.failures
    assert len(est._stage_rows) >= 3, list(est._stage_rows)
    assert all(bar.value() == 100 for _lab, bar in est._stage_rows.values())
    assert c.session.has("pose")
    for layer in ("preprocessed", "aligned_template", "probe"):
        assert v.has_layer(layer), layer
    # the default method ends with the chest shape model, shown as its own layer
    assert c.pose["registration_info"]["shape_model"]["used"], c.pose["registration_info"]["shape_model"]
    assert v.has_layer("shape_model") and "chest shape model" in est.results.text()
    assert "Predicted error" in est.results.text()

    # Review & move: a deliberate confirmation, progress, STOP halts it, then again to arrival
    assert wz.next() and wz.current_step == "review"
    rv = window.pages["review"]
    target_T = rv.target()
    assert devices_envelope_ok(c, target_T)
    assert "p_S" in rv.pose_label.text() and "chest shape model" in rv.pose_label.text()
    assert "p_S uncertainty" in rv.pose_label.text() and " mm (1 sigma" in rv.pose_label.text()
    rv.move_button.click()
    # planned first: the arm's swept envelope in the view, green (approved), then the question
    qtbot.waitUntil(lambda: rv.confirm_box is not None or "review" in c.failures, timeout=60_000)
    assert rv.confirm_box is not None and rv.confirm_box.isVisible(), c.failures
    assert rv.preview.approved and rv.preview.motions and v.has_layer("plan")
    assert "plan_ok_sweep" in v.plotter.actors and "plan_bad_sweep" not in v.plotter.actors
    # the arm is drawn at the robot's joint angles
    assert v.has_layer("robot") and v.robot_updates > 0
    rv.confirm_button.click()
    qtbot.waitUntil(lambda: rv.progress.value() >= 10 or not rv.busy, timeout=120_000)
    assert rv.busy, (c.failures, rv.state_label.text())
    window.stop_button.click()
    qtbot.waitUntil(lambda: not rv.busy, timeout=30_000)
    assert not c.moved_to_precontact
    assert "Stopped" in rv.state_label.text(), rv.state_label.text()
    assert "review" not in c.failures
    pose_at_stop = np.asarray(c.devices.robot.state().T_B_C)
    qtbot.waitUntil(lambda: c.last_tcp is not None and
                    np.linalg.norm(c.last_tcp[:3, 3] - pose_at_stop[:3, 3]) < 0.002, timeout=10_000)
    assert np.linalg.norm(pose_at_stop[:3, 3] - target_T[:3, 3]) > 0.005  # it did stop short

    assert rv.move_button.isEnabled()
    rv.move_button.click()
    qtbot.waitUntil(lambda: rv.confirm_box is not None, timeout=60_000)
    rv.confirm_button.click()
    qtbot.waitUntil(lambda: c.moved_to_precontact or "review" in c.failures, timeout=180_000)
    assert c.moved_to_precontact, c.failures
    qtbot.waitUntil(lambda: c.last_tcp is not None and
                    np.linalg.norm(c.last_tcp[:3, 3] - target_T[:3, 3]) < 0.003, timeout=10_000)
    assert wz.state("review") == StepState.DONE
    assert "pre-contact pose" in rv.state_label.text()
    events = json.loads((c.session.path / "session.json").read_text()).get("events", [])
    assert any("pre-contact" in e["message"] for e in events), events
    assert "STOP pressed" in c.session.log_file.read_text()

    # File -> Export report: the live session's examination report
    pdf = tmp_path / "live-report.pdf"
    window.export_report(pdf)
    qtbot.waitUntil(lambda: pdf.exists() or "Report failed" in window.statusBar().currentMessage(), timeout=120_000)
    assert pdf.exists(), window.statusBar().currentMessage()
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "report"))
    from pdf_pages import pages

    (t1, _), (t2, _) = pages(pdf)
    assert "operator app, simulated devices" in t1 and "p_S (probe point)" in t1
    assert "at the pre-contact pose" in t2 and "overall RMS" in t2


def devices_envelope_ok(c, T) -> bool:
    from echogui.workflow.move import approach_envelope

    env = approach_envelope(c.devices.envelope, c.surface_points())
    verdict = env.check_pose(T)
    assert verdict.ok, verdict.reasons
    return True


def _assert_partial_kept(window, qtbot, sw, words: tuple[str, ...]):
    c = window.controller
    qtbot.waitUntil(lambda: not sw.busy, timeout=60_000)
    assert c.raw_cloud is not None, (c.failures, sw.progress_label.text())
    assert not c.sweeps_complete
    assert len(c.raw_cloud.points) > 100
    assert "partial capture was kept" in sw.progress_label.text()
    assert window.wizard.state("sweeps") == StepState.FAILED
    assert window.wizard.state("estimate") == StepState.READY  # the data so far can be used
    banner = window.banner_label.text()
    assert window.banner.isVisible() and any(w.lower() in banner.lower() for w in words), banner
    saved = json.loads((c.session.path / "session.json").read_text())["files"]["sweeps"]
    assert saved["complete"] is False


def test_lidar_unplugged_mid_sweep_keeps_the_data_and_the_app_usable(window, qtbot, tmp_path):
    c = window.controller
    _fast(window)
    _connect(window, qtbot)
    _reuse_calibration(window, tmp_path)
    _plan(window, qtbot)
    sw = _start_and_wait_mid_sweep(window, qtbot)
    assert c.devices.world.command("lidar unplug") == "ok"
    _assert_partial_kept(window, qtbot, sw, ("LiDAR",))
    assert "lidar" in c.failures["sweeps"].lower()
    # the status area shows the fault (cut short so the window keeps its width; whole in the tooltip)
    qtbot.waitUntil(lambda: "LiDAR" in window.status_area.lidar.toolTip(), timeout=10_000)
    assert len(window.status_area.lidar.text()) < 200
    # usable: STOP answers, and the operator can reconnect (a fresh world and pty)
    with qtbot.waitSignal(window.stop_requested, timeout=2000):
        window.stop_button.click()
    connect = window.pages["connect"]
    assert window.wizard.go_to("connect")
    assert connect.disconnect_button.isEnabled()
    connect.disconnect_button.click()
    qtbot.waitUntil(lambda: not c.connected and not connect.busy, timeout=30_000)
    _connect(window, qtbot)
    assert c.raw_cloud is not None  # the partial cloud stays in the session


def test_protective_stop_mid_sweep_keeps_the_data_and_can_be_recovered(window, qtbot, tmp_path):
    c = window.controller
    _fast(window)
    _connect(window, qtbot)
    _reuse_calibration(window, tmp_path)
    _plan(window, qtbot)
    sw = _start_and_wait_mid_sweep(window, qtbot)
    assert c.devices.world.command("pstop") == "ok"
    _assert_partial_kept(window, qtbot, sw, ("protective stop",))
    connect = window.pages["connect"]
    qtbot.waitUntil(lambda: connect.recover_button.isVisibleTo(connect), timeout=10_000)
    assert "PROTECTIVE" in window.status_area.robot.text().upper()
    # recover: a non-blocking question first, then the unlock in a worker
    connect.recover_button.click()
    assert connect.recover_box is not None and connect.recover_box.isVisible()
    connect.recover_confirm.click()
    qtbot.waitUntil(lambda: "unlocked" in connect.state_label.text() or "Could not" in connect.state_label.text(),
                    timeout=30_000)
    assert "unlocked" in connect.state_label.text(), connect.state_label.text()
    qtbot.waitUntil(lambda: not connect.recover_button.isVisibleTo(connect), timeout=10_000)
    # usable: the sweeps can be planned and started again; Abort keeps what was captured
    _plan(window, qtbot)
    sw = _start_and_wait_mid_sweep(window, qtbot)
    sw.abort_button.click()
    qtbot.waitUntil(lambda: not sw.busy, timeout=60_000)
    assert "partial capture was kept" in sw.progress_label.text()
    assert "sweeps" not in c.failures  # an abort is the operator's choice, not a fault


def _surface_and_precontact():
    """A scanned chest surface (a flat patch where the chest lies, 22 cm above the mattress)
    and a pre-contact-like TCP pose 5 cm off it along its normal, tilted 20 deg: inside the
    work cell gate's body region, where that gate refuses every transfer."""
    from scipy.spatial.transform import Rotation

    from echogui.core import planning
    from echogui.core.geometry import make_T
    from echogui.devices.robot import kinematics as kin

    layout = planning.DEFAULT_LAYOUT
    c = planning.chest_region(layout)
    g = np.linspace(-0.15, 0.15, 31)
    x, y = np.meshgrid(g, g)
    skin_z = layout.T_B_bed[2, 3] + 0.22
    surface = np.c_[c.center_B[0] + x.ravel(), c.center_B[1] + y.ravel(), np.full(x.size, skin_z)]
    R = Rotation.from_rotvec(np.radians(20.0) * np.array([0.0, 1.0, 0.0])).as_matrix() @ kin.tool_down_rotation()
    T = make_T(R, np.array([c.center_B[0] + 0.08, c.center_B[1], skin_z]) - 0.05 * R[:, 2])
    return surface, T


def test_new_sweeps_from_the_precontact_pose_retreat_along_the_probe_axis_first(window, qtbot, tmp_path):
    """The bug: after the move to the pre-contact pose the gate refused the next sweep's
    transfer (a traceback-like refusal). Now Start asks to back out along the probe axis
    first; Cancel leaves the robot where it is; confirming retreats, then the sweeps run."""
    import threading

    from echogui.core.reconstruction import RawCloud
    from echogui.devices.acquisition import PlanRefused
    from echogui.workflow.move import clear_of_the_body, move_to_pose, tcp_now

    c = window.controller
    _fast(window)
    _connect(window, qtbot)
    _reuse_calibration(window, tmp_path)
    sw = _plan(window, qtbot)
    surface, T_pre = _surface_and_precontact()
    c.ensure_session()
    n = len(surface)
    c.set_raw_cloud(RawCloud(surface, np.zeros(n, np.int8), np.linspace(0, 1, n), np.full(n, 180.0),
                             np.full(n, 0.3)))
    assert not c.devices.envelope.check_pose(T_pre).ok  # the ordinary gate refuses the pose
    # to the pre-contact-like pose, as the Review step does (every segment gated)
    done = {}

    def go():
        try:
            done["ok"] = move_to_pose(c.devices, T_pre, speed_m_s=0.2, surface_points=surface,
                                      params=c.settings.acquisition_params())
        except Exception as exc:  # reported by the assertion below
            done["error"] = exc

    t = threading.Thread(target=go, name="test-move")
    t.start()
    qtbot.waitUntil(lambda: not t.is_alive(), timeout=120_000)
    assert done.get("ok"), done
    T_now = tcp_now(c.devices)
    assert np.linalg.norm(T_now[:3, 3] - T_pre[:3, 3]) < 0.002
    with pytest.raises(PlanRefused, match="retreat"):  # never silently: the operator is asked first
        clear_of_the_body(c.devices, surface, params=c.settings.acquisition_params())

    # Start: a question, not a refusal; Cancel keeps the robot still
    sw.start_button.click()
    box = sw.retreat_box
    assert box is not None and box.isVisible()
    assert "back out" in box.text() and "probe axis" in box.text()
    # the retreat is drawn before the question: green, approved against the scanned surface
    actors = window.viewport.plotter.actors
    assert "plan_ok_lines" in actors and "plan_bad_lines" not in actors
    assert box.defaultButton() is box.button(box.StandardButton.Cancel)
    box.button(box.StandardButton.Cancel).click()
    qtbot.waitUntil(lambda: sw.retreat_box is None, timeout=5000)
    assert not window.viewport.has_layer("plan")  # not going: the retreat is no longer shown
    assert not sw.busy and "sweeps" not in c.failures
    assert np.linalg.norm(tcp_now(c.devices)[:3, 3] - T_pre[:3, 3]) < 0.001

    # Start again and confirm: retreat along the probe axis, then the sweep's transfer passes
    stages = []
    sw._sweep_runner.progress.connect(lambda s, f: stages.append(s))
    sw.start_button.click()
    assert sw.retreat_box is not None
    sw.retreat_confirm_button.click()
    qtbot.waitUntil(lambda: any(s.startswith("sweep 1/") for s in stages) or not sw.busy, timeout=LONG)
    assert any(s.startswith("retreating") and "along the probe axis" in s for s in stages), stages[:5]
    assert any(s.startswith("moving to the start of sweep 1") for s in stages), stages[:5]
    assert any(s.startswith("sweep 1/") for s in stages), (c.failures, sw.progress_label.text(), stages[-5:])
    # the retreat ran straight back along the tool axis (out of the patient)
    t_hist, T_hist = c.devices.robot.history.window(0.0, 1e12)
    p = T_hist[:, :3, 3]
    back = -T_pre[:3, 2]
    start = int(np.argmin(np.linalg.norm(p - T_pre[:3, 3], axis=1)))
    seg = p[start:]
    seg = seg[: int(np.argmax(np.linalg.norm(np.cross(seg - T_pre[:3, 3], back), axis=1) > 0.002))]
    assert len(seg) > 10 and ((seg[-1] - T_pre[:3, 3]) @ back) > 0.01
    assert c.devices.envelope.check_pose(T_hist[start + len(seg) - 1]).ok
    # points arrive (an abort keeps them), then Abort: the operator's choice, not a failure
    qtbot.waitUntil(lambda: window.viewport.live_point_count > 500 or not sw.busy, timeout=LONG)
    assert sw.busy, (c.failures, sw.progress_label.text())
    sw.abort_button.click()
    qtbot.waitUntil(lambda: not sw.busy, timeout=60_000)
    assert "sweeps" not in c.failures, c.failures


def test_a_widened_patient_reaches_the_precontact_pose(window, qtbot, tmp_path):
    """A patient of the widened population (a tune-family trial, never validate or test):
    right arm 50° abducted, 7.5 cm off the bed's midline, breathing 9 mm at 16 a minute. The
    live world holds it; the app's own sweeps, the default estimate, and the move. Its live
    captures put the predicted error at 9-11 mm, around the bound: when it is not converged
    the Review page says so and the operator's confirmed move still goes (the point is then
    checked against the truth all the same)."""
    from echogui.core.evaluation import tangential_error

    c, wz = window.controller, window.wizard
    _fast(window)
    window.settings.phantom = "tune:8:1"
    window.apply_settings(window.settings)
    _connect(window, qtbot)
    info = c.devices.world.info
    assert info["phantom"] == "tune-08" and info["posture_family"] == "abducted", info
    assert info["patient_spec"]["breathing"]["amplitude_m"] > 0.005
    _reuse_calibration(window, tmp_path)
    sw = _plan(window, qtbot)
    sw.start_button.click()
    qtbot.waitUntil(lambda: (c.raw_cloud is not None and not sw.busy) or "sweeps" in c.failures, timeout=LONG)
    assert c.sweeps_complete, (c.failures, sw.progress_label.text())

    assert wz.go_to("estimate")
    est = window.pages["estimate"]
    est.run_button.click()
    qtbot.waitUntil(lambda: (c.pose is not None and not est.busy) or "estimate" in c.failures, timeout=LONG)
    assert c.pose is not None, c.failures
    assert c.pose["method"] == "ours", c.pose["reason"]
    e = tangential_error(np.asarray(c.pose["probe_point_m"]), np.asarray(c.pose["probe_normal"]),
                         np.asarray(info["pmi_B"]))
    assert e < 0.020, (e, c.pose["uncertainty_m"])  # what converged promises; this trial keeps it either way
    assert c.pose["converged"] or "predicted error" in c.pose["reason"]

    assert wz.go_to("review")
    rv = window.pages["review"]
    assert c.pose["converged"] or "NOT converged" in rv.pose_label.text()
    target_T = rv.target()
    assert devices_envelope_ok(c, target_T)
    rv.move_button.click()
    # planned first (the arm's swept envelope in the view), then the question
    qtbot.waitUntil(lambda: rv.confirm_box is not None or "review" in c.failures, timeout=60_000)
    assert rv.confirm_box is not None and rv.preview.approved, c.failures
    rv.confirm_button.click()
    qtbot.waitUntil(lambda: c.moved_to_precontact or "review" in c.failures, timeout=180_000)
    assert c.moved_to_precontact, c.failures
    qtbot.waitUntil(lambda: c.last_tcp is not None and
                    np.linalg.norm(c.last_tcp[:3, 3] - target_T[:3, 3]) < 0.003, timeout=10_000)
