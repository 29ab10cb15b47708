"""Sweeps pass over the left chest at the clearance, for every shipped body, and the gate of the
work cell approves them and the calibration tour."""

import numpy as np
import pytest

from echogui.core import calibration_planning as CP
from echogui.core import planning as P
from echogui.core.phantoms import list_phantoms, load_phantom
from echogui.devices.sim.scene import build_scene

LAYOUT = P.DEFAULT_LAYOUT


def test_chest_region_from_the_bed_placement():
    r = P.chest_region(LAYOUT)
    np.testing.assert_allclose(r.head_axis, [0, 1, 0])
    np.testing.assert_allclose(r.anterior_axis, [0, 0, 1])
    np.testing.assert_allclose(r.left_axis, [1, 0, 0])
    bed = LAYOUT.T_B_bed[:3, 3]
    assert r.center_B[0] == pytest.approx(bed[0])  # midline
    assert r.center_B[2] == pytest.approx(bed[2] + LAYOUT.chest_max_height_m)


@pytest.fixture(scope="module")
def paths():
    return P.sweep_paths(P.chest_region(LAYOUT), P.NOMINAL_T_C_L, clearance_m=0.10)


def test_two_sweeps_parallel_to_the_head_axis_over_the_left_chest(paths):
    assert len(paths) == 2
    r = P.chest_region(LAYOUT)
    for p in paths:
        d = p.T_end[:3, 3] - p.T_start[:3, 3]
        assert np.degrees(np.arccos(d @ r.head_axis / np.linalg.norm(d))) < 0.01
        # the LiDAR's sector centre ray meets the chest-top level on the patient's left
        T_B_L = p.T_start @ P.NOMINAL_T_C_L
        view = -T_B_L[:3, 0]
        s = (r.center_B[2] - T_B_L[2, 3]) / view[2]
        hit = T_B_L[:3, 3] + s * view
        assert hit[0] - r.center_B[0] == pytest.approx(p.lateral_offset_m, abs=1e-9)
        assert p.lateral_offset_m > 0.03
        # scan plane across the body: its normal along the head axis
        z_L = T_B_L[:3, 2]
        assert abs(z_L @ r.head_axis) > 0.99
        # the tip is exactly d_safe above the highest expected skin
        assert p.T_start[2, 3] == pytest.approx(r.center_B[2] + 0.10)
    tilts = [np.degrees(np.arctan2(-p.T_start[0, 2], -p.T_start[2, 2])) for p in paths]
    assert tilts[0] * tilts[1] < 0 and all(8 < abs(t) < 16 for t in tilts)


@pytest.mark.parametrize("name", list_phantoms())
def test_sweeps_clear_and_cover_every_shipped_body(paths, name):
    ph = load_phantom(name)
    scene = build_scene(ph, with_bed=False, with_board=False, with_room=False, patient_T_B=LAYOUT.T_B_bed)
    for p in paths:
        # probe tip over the whole sweep: >= 10 cm above the skin below it
        u = np.linspace(0, 1, 60)[:, None]
        tips = p.T_start[:3, 3] * (1 - u) + p.T_end[:3, 3] * u
        h = scene.cast(tips, np.broadcast_to([0, 0, -1.0], tips.shape))
        assert np.nanmin(np.where(np.isfinite(h.distance_m), h.distance_m, np.nan)) >= 0.10 - 1e-6
        # the scan plane travels from below the xiphoid to beyond the clavicles
        y_plane = np.array([(T @ P.NOMINAL_T_C_L)[1, 3] for T in (p.T_start, p.T_end)])
        to_B = LAYOUT.T_B_bed[1, 3]
        assert y_plane.min() < ph.landmarks_m["xiphisternal_junction"][1] + to_B - 0.10
        assert y_plane.max() > ph.landmarks_m["sternoclavicular_joint_left"][1] + to_B
    # halfway along the first sweep, the sector's centre ray lands on the body
    mid = 0.5 * (paths[0].T_start + paths[0].T_end)
    T_B_L = mid @ P.NOMINAL_T_C_L
    h = scene.cast([T_B_L[:3, 3]], [-T_B_L[:3, 0]])
    assert h.geometry[0] == 0


def test_other_patient_axes():
    c = np.array([0.0, -0.5, 0.1])
    ps = P.sweep_paths(c, P.NOMINAL_T_C_L, clearance_m=0.1, length_m=0.3, head_axis="-x", anterior_axis="+z")
    left = np.cross([-1.0, 0, 0], [0, 0, 1.0])  # patient's left = head x anterior = +y here
    for p in ps:
        d = p.T_end[:3, 3] - p.T_start[:3, 3]
        assert d @ [-1.0, 0, 0] > 0.29
        T_B_L = p.T_start @ P.NOMINAL_T_C_L
        view = -T_B_L[:3, 0]
        hit = T_B_L[:3, 3] + (c[2] - T_B_L[2, 3]) / view[2] * view
        assert (hit - c) @ left == pytest.approx(p.lateral_offset_m, abs=1e-9)
    with pytest.raises(ValueError):
        P.sweep_paths(c, head_axis="+z", anterior_axis="+z")


def test_planned_motions_pass_the_safety_gate_of_this_work_cell(paths):
    """With SafetyConfig built from the layout's hints, the real gate approves both sweeps,
    the transfer between them and every move of the default (seed 0) calibration tour."""
    from echogui.devices.safety import SafetyConfig, SafetyEnvelope

    poses = CP.calibration_poses(LAYOUT.board_T_B, n=20, seed=0)
    env = SafetyEnvelope(SafetyConfig(**LAYOUT.safety_hints()))
    for p in paths:
        env.approve_linear(p.T_start, p.T_end, p.speed_m_s, 0.1)
    env.approve_linear(paths[0].T_end, paths[1].T_start, 0.1, 0.25)
    for a, b in zip(poses[:-1], poses[1:]):
        env.approve_linear(a, b, 0.1, 0.25)
    # and it is not a gate that approves anything: the tip 5 cm into the chest envelope
    low = paths[0].T_start.copy()
    low[2, 3] = LAYOUT.T_B_bed[2, 3] + LAYOUT.chest_max_height_m - 0.05
    assert not env.check_pose(low).ok
