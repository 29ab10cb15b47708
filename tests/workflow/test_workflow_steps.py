"""The workflow without Qt and without devices: the examination model and its session, and the
steps' pure parts (the steps with devices run in tests/gui/test_exam_session.py and the GUI
flow tests)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from echogui.core.calibration import CalibrationParams, calibrate
from echogui.core.geometry import T_to_pose_vector, make_T
from echogui.core.reconstruction import reconstruct
from echogui.core.session import Session
from echogui.devices.lidar.samples import SampleBlock
from echogui.devices.robot.state import PoseHistory
from echogui.devices.sim.capture import SimOptions, simulate_calibration, simulate_sweeps
from echogui.workflow.calibrate import board_points_B
from echogui.workflow.estimate import estimate_params
from echogui.workflow.examination import Examination
from echogui.workflow.move import precontact_pose
from echogui.workflow.sweeps import live_points

SRC = Path(__file__).resolve().parents[2] / "src"


@pytest.fixture(scope="module")
def captures():
    cal, cal_truth = simulate_calibration(SimOptions(n_poses=12, revolutions=2.0))
    sweeps, sweep_truth = simulate_sweeps(SimOptions())
    return cal, cal_truth, sweeps, sweep_truth


class Recorder(Examination):
    def __init__(self):
        self.heard = []
        super().__init__()

    def _changed(self, *aspects):
        self.heard.append(aspects)


def test_the_examination_saves_what_it_records_and_reopens_it(captures, tmp_path):
    cal, cal_truth, sweeps, truth = captures
    exam = Recorder()
    s = exam.start_session(Session.create(tmp_path, name="t"))
    result = calibrate(cal, CalibrationParams())
    exam.set_calibration_capture(cal)
    exam.set_calibration(result)
    s.save_sweep_capture(sweeps, complete=True)  # as the acquisition does while sweeping
    exam.set_sweeps(s.load_sweeps(), complete=True)
    cloud = reconstruct(sweeps, np.asarray(truth["T_C_L"]))
    exam.pose = {"stale": True}
    exam.set_raw_cloud(cloud)
    assert exam.pose is None  # a new cloud invalidates the pose computed from the old one
    assert exam.heard == [("session",), (), ("calibration",), (), ("cloud", "pose")]
    exam.detach_log()

    again = Recorder()
    assert again.open_session(s.path) == []
    assert again.offline and again.sweeps_complete
    assert np.allclose(again.calibration.T_C_L, result.T_C_L)
    assert np.allclose(again.raw_points, cloud.points)
    assert again.heard == [("session", "calibration", "cloud", "pose", "marker")]
    assert "session created" in s.log_file.read_text()
    again.detach_log()


def test_a_failed_save_keeps_the_result_in_memory(captures, tmp_path):
    exam = Recorder()
    failed = []
    exam._save_failed = lambda what, exc: failed.append(what)
    s = exam.start_session(Session.create(tmp_path))
    exam.detach_log()
    shutil.rmtree(s.path)
    s.path.write_text("a file where the session folder was")  # every write into it fails, even as root
    exam.set_marker(np.array([0.1, 0.2, 0.3]))
    assert failed == ["marker"]
    assert np.allclose(exam.marker, [0.1, 0.2, 0.3])


def test_board_points_lie_on_the_board(captures):
    cal, truth, _, _ = captures
    p = board_points_B(cal, np.asarray(truth["T_C_L"]))
    n, d = np.asarray(truth["board_plane_B"]["normal"]), truth["board_plane_B"]["offset_m"]
    assert len(p) > 1000
    assert np.median(np.abs(p @ n + d)) < 0.002


def test_live_points_are_the_reconstruction_of_their_block(captures):
    _, _, sweeps, truth = captures
    history = PoseHistory()
    history.extend(sweeps["robot_t"], np.array([T_to_pose_vector(T) for T in sweeps["robot_tcp_poses"]]))

    class RobotAtRest:  # what live_points reads of a robot: its pose history and state
        def __init__(self, h):
            self.history = h

        def state(self):
            raise AssertionError("not needed while the history covers the block")

    k = slice(4000, 6000)
    block = SampleBlock(sweeps["lidar_t"][k], sweeps["angle_deg"][k], sweeps["range_m"][k], sweeps["quality"][k],
                        np.zeros(2000, bool))
    T_C_L = np.asarray(truth["T_C_L"])
    shown = live_points(block, RobotAtRest(history), T_C_L)
    full = reconstruct(sweeps, T_C_L)
    inside = (full.t >= block.t.min()) & (full.t <= block.t.max())
    assert len(shown) == inside.sum() > 100
    assert np.allclose(shown, full.points[inside], atol=1e-4)


def test_precontact_pose_is_the_estimates_or_the_normal_backed_off():
    T = make_T(np.diag([1.0, -1.0, -1.0]), [0.1, 0.2, 0.3])
    pose = {"probe_point_m": [0.1, 0.2, 0.3], "probe_normal": [0.0, 0.0, 2.0], "probe_pose": T.tolist()}
    assert np.allclose(precontact_pose(pose, 0.05)[:3, 3], [0.1, 0.2, 0.35])
    pose["precontact_pose"] = np.eye(4).tolist()
    assert np.allclose(precontact_pose(pose, 0.05), np.eye(4))


def test_estimate_params_leave_the_simulated_subject_out():
    p = estimate_params("female", "+y", "+z", standoff_m=0.04, exclude_subject="male_stocky")
    assert p.template == "female" and p.probe.standoff_m == 0.04
    assert p.registration.atlas_exclude == ("male_stocky",)
    assert estimate_params().registration.atlas_exclude == ()


def test_the_workflow_imports_no_qt():
    code = ("import sys, echogui.workflow.exam, echogui.workflow.status; "
            "sys.exit(any(m.split('.')[0] in ('PySide6', 'shiboken6') for m in sys.modules))")
    assert subprocess.run([sys.executable, "-c", code], env=dict(os.environ, PYTHONPATH=str(SRC))).returncode == 0
