"""Surface metrics, tangential error and the trials report, on cases with known answers."""

import csv
import json

import numpy as np
import pytest

import synthetic_body as sb
from echogui.cli import main
from echogui.core.errors import InputError
from echogui.core.evaluation import (read_trials_csv, surface_metrics, tangential_error, trials_report,
                                     write_trials_outputs)
from echogui.core.io import write_cloud_ply


def test_tangential_error_matches_the_paper_projection():
    p_S = np.array([0.1, 0.2, 0.3])
    n = np.array([0.0, 0.0, 2.0])  # not unit: normalised inside
    marker = p_S + np.array([0.03, -0.04, 0.015])  # 15 mm above the skin, 50 mm along it
    assert np.isclose(tangential_error(p_S, n, marker), 0.05)
    rows = tangential_error(np.tile(p_S, (3, 1)), np.tile(n, (3, 1)), np.tile(marker, (3, 1)))
    assert rows.shape == (3,) and np.allclose(rows, 0.05)


@pytest.fixture(scope="module")
def surface_case():
    rng = np.random.default_rng(0)
    gt = sb.true_surface_points(sb.MALE, step=0.003)
    cloud = gt[rng.choice(len(gt), 6000, replace=False)] + rng.normal(0, 0.0015, (6000, 3))
    return gt, cloud


def test_surface_metrics_on_a_noisy_copy(surface_case):
    gt, cloud = surface_case
    m = surface_metrics(cloud, gt)
    assert m["f_icp"] > 0.97 and m["c_l"] > 0.99
    assert 0.0015 < m["e_rmse_m"] < 0.0035 and m["e95_m"] < 0.006
    assert m["unaligned"]["e_rmse_m"] == pytest.approx(m["e_rmse_m"], abs=5e-4)


def test_alignment_removes_a_rigid_offset_but_unaligned_keeps_it(surface_case):
    gt, cloud = surface_case
    c, s = np.cos(np.radians(4)), np.sin(np.radians(4))
    moved = cloud @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + np.array([0.02, -0.015, 0.01])
    m = surface_metrics(moved, gt)
    assert m["e_rmse_m"] < 0.0035 and m["c_l"] > 0.98
    assert m["unaligned"]["e_rmse_m"] > 0.006 and m["unaligned"]["c_l"] < 0.8


def test_mesh_ground_truth_gives_surface_distances():
    mesh = sb.torso_mesh(sb.MALE, step=0.004)
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    pts = sb.true_surface_points(sb.MALE, step=0.005) + np.array([0, 0, 0.001])  # 1 mm above
    m = surface_metrics(pts, V, F)
    assert m["ground_truth"] == "mesh" and m["unaligned"]["e_rmse_m"] == pytest.approx(0.001, abs=3e-4)


def _trials_rows(sd_within=0.002, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for s, base in zip("ABCDE", (0.010, 0.020, 0.030, 0.015, 0.025)):
        for t in range(3):
            p = rng.normal(0, 0.1, 3)
            n = np.array([0, 0, 1.0])
            e = base + rng.normal(0, sd_within)
            ang = rng.uniform(0, 2 * np.pi)
            m = p + e * np.array([np.cos(ang), np.sin(ang), 0]) + np.array([0, 0, 0.015])
            rows.append({"subject": f"P{s}", "trial": str(t + 1), "probe_x_m": p[0], "probe_y_m": p[1],
                         "probe_z_m": p[2], "normal_x": 0.0, "normal_y": 0.0, "normal_z": 1.0,
                         "marker_x_m": m[0], "marker_y_m": m[1], "marker_z_m": m[2]})
    return rows


def test_trials_report_statistics():
    rows = _trials_rows()
    rep = trials_report(rows)
    e = np.array([t["e_par_m"] for t in rep["trials"]]).reshape(5, 3)
    assert np.allclose([rep["per_subject"][f"P{s}"]["mean_m"] for s in "ABCDE"], e.mean(axis=1))
    assert np.allclose([rep["per_subject"][f"P{s}"]["sd_m"] for s in "ABCDE"], e.std(axis=1, ddof=1))
    # Within-subject SD = sqrt(pooled within variance) = sqrt(mean of the per-subject variances).
    assert rep["within_subject_sd_m"] == pytest.approx(np.sqrt(np.mean(e.var(axis=1, ddof=1))))
    assert rep["icc_form"] == "ICC(1,1)"
    assert rep["icc"] > 0.8  # between-subject spread (±7 mm) >> within (2 mm)
    # ICC(1,1) by hand: (MSB - MSW) / (MSB + (k-1) MSW)
    k = 3
    msb = k * np.var(e.mean(axis=1), ddof=1)
    msw = np.mean(e.var(axis=1, ddof=1))
    assert rep["icc"] == pytest.approx((msb - msw) / (msb + (k - 1) * msw))
    assert rep["icc_all"]["ICC(1,1)"]["ICC"] == pytest.approx(rep["icc"])


def test_identical_subjects_have_low_icc():
    # Relabel so every subject gets one trial of each base error: the subjects no longer
    # differ, all variance is within-subject.
    rows = _trials_rows(sd_within=0.004, seed=2)
    rep = trials_report([dict(r, subject="P" + str(i % 5)) for i, r in enumerate(rows)])
    assert rep["icc"] < 0.6


def _write_csv(path, rows):
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def test_evaluate_trials_cli_writes_the_report(tmp_path, capsys):
    _write_csv(tmp_path / "TRIALS.csv", _trials_rows())
    assert main(["evaluate-trials", str(tmp_path / "TRIALS.csv"), "-o", str(tmp_path / "rep")]) == 0
    for f in ("trials.csv", "subjects.csv", "report.json", "strip_plot.png"):
        assert (tmp_path / "rep" / f).stat().st_size > 0
    rep = json.loads((tmp_path / "rep" / "report.json").read_text())
    assert rep["n_trials"] == 15 and rep["icc_form"] == "ICC(1,1)"
    assert "ICC(1,1)" in capsys.readouterr().err


def test_evaluate_trials_bad_input_is_exit_2(tmp_path, capsys):
    rows = _trials_rows()
    bad = [dict(r) for r in rows]
    bad[4]["marker_y_m"] = "abc"
    _write_csv(tmp_path / "bad.csv", bad)
    assert main(["evaluate-trials", str(tmp_path / "bad.csv")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "line 6" in err[0]
    (tmp_path / "cols.csv").write_text("subject,trial\nA,1\n")
    assert main(["evaluate-trials", str(tmp_path / "cols.csv")]) == 2
    assert "lacks the column" in capsys.readouterr().err
    with pytest.raises(InputError):
        read_trials_csv(tmp_path / "missing.csv")


def test_evaluate_surface_cli(surface_case, tmp_path, capsys):
    gt, cloud = surface_case
    write_cloud_ply(tmp_path / "cloud.ply", cloud)
    write_cloud_ply(tmp_path / "gt.ply", gt)
    assert main(["evaluate-surface", str(tmp_path / "cloud.ply"), str(tmp_path / "gt.ply"),
                 "-o", str(tmp_path / "METRICS.json")]) == 0
    m = json.loads((tmp_path / "METRICS.json").read_text())
    for k in ("f_icp", "e_icp_m", "c_l", "e_rmse_m", "e95_m", "unaligned"):
        assert k in m
    for k in ("c_l", "e_rmse_m", "e95_m"):
        assert k in m["unaligned"]
    assert (tmp_path / "METRICS.png").stat().st_size > 10_000
    write_cloud_ply(tmp_path / "mm.ply", cloud * 1000)
    assert main(["evaluate-surface", str(tmp_path / "mm.ply"), str(tmp_path / "gt.ply")]) == 2
    assert "millimetres" in capsys.readouterr().err


def _plane_mesh(half=0.2, step=0.01):
    g = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(g, g)
    V = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    n = len(g)
    i = (np.arange(n - 1)[:, None] * n + np.arange(n - 1)[None, :]).ravel()
    F = np.r_[np.c_[i, i + 1, i + n], np.c_[i + 1, i + n + 1, i + n]]
    return V, F


def test_region_metrics_are_distances_to_the_mesh_and_coverage_of_the_visible_surface():
    from echogui.core.evaluation_surface import in_region_P, region_surface_metrics, visible_surface_samples

    V, F = _plane_mesh()
    region = (0.1, -0.1, 0.1)
    cover = visible_surface_samples(V, F, np.eye(4), region, spacing_m=0.004)
    assert len(cover) > 2000 and np.allclose(cover[:, 2], 0.0, atol=1e-6)
    rng = np.random.default_rng(0)
    # A cloud 2 mm above the plane over the region's left half only (x < 0), and points
    # outside the region that must not count in the distances.
    xy = np.c_[rng.uniform(-0.1, 0.0, 20000), rng.uniform(-0.1, 0.1, 20000)]
    cloud = np.r_[np.c_[xy, np.full(len(xy), 0.002)], [[0.15, 0.0, 0.05]]]
    m = region_surface_metrics(cloud, in_region_P(cloud, np.eye(4), region), V, F, cover)
    assert m["e_rmse_m"] == pytest.approx(0.002, abs=1e-5) and m["e95_m"] == pytest.approx(0.002, abs=1e-5)
    assert m["n_points"] == 20000
    # The left half, and the right's first sqrt(5^2 - 2^2) = 4.6 mm of the 200 mm width.
    assert m["coverage"] == pytest.approx(0.5 + 0.0046 / 0.2, abs=0.012)


def test_the_chest_region_comes_from_the_landmarks():
    from echogui.core.evaluation_surface import chest_region_P
    from echogui.core.phantoms import load_phantom

    ph = load_phantom("male_muscular")
    half, y_lo, y_hi = chest_region_P(ph.landmarks_m)
    assert y_lo < ph.pmi_m[1] < y_hi and abs(ph.pmi_m[0]) < half
    assert 0.1 < half < 0.25 and 0.15 < y_hi - y_lo < 0.3
