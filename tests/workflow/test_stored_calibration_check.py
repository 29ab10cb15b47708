"""The quick check of a stored calibration on the live simulated world (workflow.calibrate.
check_stored through the real drivers): it passes the mount the calibration was made on and
rejects the LiDAR moved on its holder (the world's `mount` command) by 2 mm or 0.5 deg; the
single moves along every axis are covered on synthetic captures in
tests/core/test_calibration_fast.py."""

from __future__ import annotations

import numpy as np
import pytest

from echogui.core.calibration import CalibrationParams, calibrate
from echogui.core.session import Session
from echogui.devices.acquisition import AcquisitionParams
from echogui.devices.profile import DeviceProfile
from echogui.devices.sim.capture import SimOptions, simulate_calibration
from echogui.workflow.calibrate import check_stored
from echogui.workflow.connect import connect



def fresh_loopback_host() -> str:
    """A loopback address of this test's own (tests/devices/conftest.py's scheme, second
    octet 60-89: clear of the device and GUI tests' ranges)."""
    import os

    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    w = int(worker[2:]) if worker[2:].isdigit() else 0
    return f"127.{60 + w % 30}.{os.getpid() % 250}.7"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600), pytest.mark.xdist_group("live_world")]


@pytest.fixture(scope="module")
def stored():
    """A previous session's calibration, from the offline simulator (the world's true mount)."""
    capture, _truth = simulate_calibration(SimOptions())
    return calibrate(capture, CalibrationParams())


def test_the_check_reuses_the_mount_it_fits_and_rejects_a_moved_lidar(stored, tmp_path):
    devices = connect(DeviceProfile(robot_host=fresh_loopback_host(), phantom="standin", seed=1))
    session = Session.create(tmp_path)
    try:
        stages = []
        run = check_stored(devices, session, stored, params=AcquisitionParams(), progress=lambda s, f: stages.append(s))
        assert run.check.passed, run.check.summary()
        assert run.check.lines_used == 4 and len(run.capture["tcp_poses"]) == 4
        assert any(s.startswith("recording pose 4/4") for s in stages)
        assert session.has("calibration_check") and session.has("calibration_check_capture")
        assert not session.has("calibration_capture")  # the check does not pose as a calibration
        assert len(run.board_points_B) > 500
        for move in ("0 2 0 0 0 0", "-2 0 0 0 0 0", "0 0 0 0 0 0.5"):
            assert "T_C_L_true" in devices.world.command(f"mount {move}")
            c = check_stored(devices, session, stored).check
            assert not c.passed, (move, c.summary())
            assert c.offset_m > c.params["max_offset_m"] and "moved" in c.reason
        devices.world.command("mount 0 0 0 0 0 0")
        again = check_stored(devices, session, stored).check
        assert again.passed, again.summary()
        assert np.isfinite(again.residual_rms_m)
    finally:
        devices.close()
