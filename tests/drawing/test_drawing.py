"""The 3D view's data without a display: meshes where the layers say, the live sample uniform."""

import numpy as np

from echogui.core.geometry import SECTOR_DEG, make_T
from echogui.drawing import meshes
from echogui.drawing.points import StreamSample, decimate


def test_the_scan_fan_spans_the_sector_in_the_lidar_plane():
    fan = meshes.scan_fan(SECTOR_DEG, range_m=0.5)
    p = np.asarray(fan.points)
    tips = p[np.linalg.norm(p, axis=1) > 0.4]
    ang = np.degrees(np.arctan2(tips[:, 1], tips[:, 0])) % 360
    assert np.allclose(p[:, 2], 0) and np.isclose(ang.min(), SECTOR_DEG[0]) and np.isclose(ang.max(), SECTOR_DEG[1])


def test_the_probe_glyphs_mark_the_point_the_normal_and_the_precontact_point():
    T = make_T(np.diag([1.0, -1.0, -1.0]), [0.1, 0.2, 0.3])
    glyphs = meshes.probe_pose([0.1, 0.2, 0.3], [0, 0, 2.0], T, precontact_m=[0.1, 0.2, 0.35])
    names = [g.suffix for g in glyphs]
    assert names == ["_p", "_n", "_a0", "_a1", "_a2", "_pre"]
    assert np.allclose(glyphs[0].mesh.center, [0.1, 0.2, 0.3], atol=1e-3)
    arrow = np.asarray(glyphs[1].mesh.points)
    assert np.isclose(arrow[:, 2].max(), 0.38, atol=1e-3)  # 8 cm along the unit normal
    assert np.allclose(glyphs[-1].mesh.center, [0.1, 0.2, 0.35], atol=1e-3)


def test_refused_sweeps_are_drawn_red():
    glyphs = meshes.sweep_paths([(np.zeros(3), np.ones(3), True), (np.zeros(3), np.ones(3), False)])
    assert [g.style["color"] for g in glyphs] == [meshes.COLOURS["path_ok"]] * 2 + [meshes.COLOURS["path_bad"]] * 2


def test_the_stream_sample_is_uniform_over_everything_streamed():
    s = StreamSample(1000)
    for k in range(50):  # 50 blocks of 200 points: point i has x = i
        s.add(np.c_[np.arange(k * 200, (k + 1) * 200), np.zeros((200, 2))])
    assert s.seen == 10_000 and s.n == 1000
    counts = np.histogram(s.points[:, 0], bins=10, range=(0, 10_000))[0]
    assert counts.min() > 60 and counts.max() < 140  # ~100 per tenth of the stream
    s.clear()
    assert s.seen == 0 and len(s.points) == 0


def test_decimation_is_a_stable_subset():
    pts = np.random.default_rng(1).normal(size=(5000, 3))
    a, b = decimate(pts, 500), decimate(pts, 500)
    assert len(a) == 500 and np.array_equal(a, b)
    assert len(np.unique(a, axis=0)) == 500 and decimate(pts[:10], 500).shape == (10, 3)


def test_the_calibration_plots_bar_every_pose_and_mark_the_outliers():
    from matplotlib.figure import Figure

    from echogui.drawing.calibration_plots import draw_empty, draw_report

    ax_rms, ax_hist = Figure().subplots(1, 2)
    draw_report(ax_rms, ax_hist, np.full(20, 0.0018), np.random.default_rng(0).normal(0, 0.0018, 2000), 0.0018, [3])
    bars = ax_rms.patches
    assert len(bars) == 20 and len(ax_hist.patches) == 60
    assert bars[3].get_facecolor() != bars[0].get_facecolor()  # the outlier pose is red
    draw_empty(ax_rms, ax_hist)
    assert not ax_rms.patches and ax_rms.texts[0].get_text() == "no calibration yet"


def test_the_arm_parts_are_rigid_in_their_frames_and_reach_the_tcp():
    from echogui.core import kinematics as kin
    from echogui.core.geometry import transform_points
    from echogui.drawing import robot

    parts = robot.arm_parts()
    assert [p.index for p in parts] == [0, 1, 2, 3, 4, 5, 6, 6]
    rng = np.random.default_rng(1)
    for q in (kin.HOME_Q, rng.uniform(-2, 2, 6)):
        poses = robot.part_poses(q)
        F = kin.joint_frames(q)
        # link k spans from frame k-1's origin to frame k's, whatever the joint angles
        for k in range(1, 7):
            pts = transform_points(poses[k], np.asarray(parts[k].mesh.points))
            for origin in (F[k - 1][:3, 3], F[k][:3, 3]):
                assert np.min(np.linalg.norm(pts - origin, axis=1)) < 0.08
        tool = transform_points(poses[7], np.asarray(parts[7].mesh.points))
        tcp = kin.fk(q, kin.tcp_transform())[:3, 3]
        assert np.min(np.linalg.norm(tool - tcp, axis=1)) < 0.02  # the probe ends at the TCP
    sk = robot.skeleton(kin.HOME_Q)
    assert sk.shape == (8, 3) and np.allclose(sk[-1], kin.fk(kin.HOME_Q, kin.tcp_transform())[:3, 3])


def test_the_swept_envelope_is_coloured_by_the_verdict_and_follows_the_arm():
    from echogui.core import kinematics as kin
    from echogui.core.trajectory import JointPath
    from echogui.drawing import robot

    Q = JointPath(kin.HOME_Q, kin.HOME_Q + [0.5, 0.2, -0.2, 0, 0.3, 0]).qs(np.linspace(0, 1, 40))
    glyphs = robot.swept_envelope([(Q, True), (Q[:10], False)])
    by = {g.suffix: g for g in glyphs}
    assert set(by) == {"_ok_sweep", "_ok_lines", "_bad_sweep", "_bad_lines"}
    assert by["_ok_sweep"].style["color"] == meshes.COLOURS["path_ok"]
    assert by["_bad_lines"].style["color"] == meshes.COLOURS["path_bad"]
    pts = np.asarray(by["_ok_sweep"].mesh.points)
    for q in (Q[0], Q[-1]):  # the arm's outline at both ends is on the envelope
        assert np.allclose(pts[np.argmin(np.linalg.norm(pts - robot.skeleton(q)[-1], axis=1))],
                           robot.skeleton(q)[-1])
    assert robot.swept_envelope([]) == []
    lines_only = {g.suffix for g in robot.swept_envelope([(Q, True), (Q[:10], False)], surfaces=False)}
    assert lines_only == {"_ok_lines", "_bad_lines"}   # a long tour: no translucent surfaces
