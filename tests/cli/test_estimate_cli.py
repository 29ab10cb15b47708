"""`echogui preprocess` and `echogui estimate` end to end on PLY files (in-process main())."""

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest

# The stand-in body generator lives with the core tests (no conftest here: tests/cli is shared).
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core"))
import synthetic_body as sb  # noqa: E402
from echogui.cli import main  # noqa: E402
from echogui.core.io import read_cloud_ply, write_cloud_ply  # noqa: E402


def _write_template(d, kind, tpl):
    write_cloud_ply(d / f"{kind}.ply", tpl.points)
    (d / f"{kind}.json").write_text(json.dumps({"kind": kind, "points_file": f"{kind}.ply", "p_T": list(tpl.p_T),
                                                "n_T": list(tpl.n_T), "source_phantoms": [f"standin_{kind}"]}))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("est")
    tdir = d / "templates"
    tdir.mkdir()
    _write_template(tdir, "male", sb.make_template(sb.MALE))
    _write_template(tdir, "female", sb.make_template(sb.FEMALE))
    # the default method ('ours') fits its MakeHuman chest model: a simulated capture of a
    # shipped MakeHuman body (not in the model) is what it is for
    from echogui.core.reconstruction import reconstruct
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    arr, truth = simulate_sweeps(SimOptions(phantom="male_muscular", seed=2, patient_shift_m=(0.01, -0.02),
                                            patient_yaw_deg=3.0, clearance_m=0.2))
    raw = np.asarray(reconstruct(arr, np.asarray(truth["T_C_L"])).points)
    write_cloud_ply(d / "raw.ply", raw)
    return d, tdir, raw, np.asarray(truth["pmi_B"])


def test_estimate_writes_pose_json(files, capsys):
    d, tdir, _, gt = files
    rc = main(["estimate", str(d / "raw.ply"), "-o", str(d / "pose.json"), "--template", "male",
               "--templates-dir", str(tdir)])
    assert rc == 0, capsys.readouterr().err
    pose = json.loads((d / "pose.json").read_text())
    for k in ("probe_point_m", "probe_normal", "probe_pose", "template", "scale", "fitness", "inlier_rmse_m",
              "converged", "elapsed_s"):
        assert k in pose
    assert pose["converged"] is True and pose["template"] == "male"
    p, n = np.array(pose["probe_point_m"]), np.array(pose["probe_normal"])
    e = (gt - p) - ((gt - p) @ n) * n
    assert np.linalg.norm(e) < 0.02
    assert np.array(pose["probe_pose"]).shape == (4, 4)


def test_the_prediction_is_recorded_and_the_reference_methods_make_none(files, tmp_path):
    d, tdir, _, _ = files
    for method in ("ours", "paper"):
        assert main(["estimate", str(d / "raw.ply"), "-o", str(tmp_path / f"{method}.json"), "--template", "male",
                     "--templates-dir", str(tdir), "--method", method, "--quiet"]) in (0, 3)
    ours, paper = (json.loads((tmp_path / f"{m}.json").read_text()) for m in ("ours", "paper"))
    assert ours["method"] == "ours" and paper["method"] == "paper"
    assert ours["uncertainty_m"] > 0 and paper["uncertainty_m"] is None
    from echogui.core.registration.params import OursParams

    assert ours["converged"] == (ours["uncertainty_m"] <= OursParams().converged_max_m) and (ours["converged"] or ours["reason"])
    assert isinstance(ours["registration_info"]["shape_model"]["used"], bool)


def test_same_input_same_pose(files, tmp_path):
    d, tdir, _, _ = files
    for name in ("a.json", "b.json"):
        assert main(["estimate", str(d / "raw.ply"), "-o", str(tmp_path / name), "--template", "male",
                     "--templates-dir", str(tdir), "--quiet"]) == 0
    a, b = (json.loads((tmp_path / n).read_text()) for n in ("a.json", "b.json"))
    assert a["probe_point_m"] == b["probe_point_m"] and a["probe_pose"] == b["probe_pose"]


def test_preprocess_writes_points(files, capsys):
    d, _, _, _ = files
    assert main(["preprocess", str(d / "raw.ply"), "-o", str(d / "clean.ply")]) == 0
    pts, attrs = read_cloud_ply(d / "clean.ply")
    assert 2000 < len(pts) and "normals" in attrs
    err = capsys.readouterr().err
    # every stage with its time, the whole in wall and CPU time, and what the surface fit did
    assert re.search(r"body \d+ \(\d+\.\d\d s\) -> surface \d+ \(\d+\.\d\d s\); \d+\.\d\d s \(\d+\.\d\d s CPU\)", err), err
    assert "Denoised surface:" in err


def _one_error_line(capsys, *words):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    for w in words:
        assert w in err[0]


def test_millimetre_cloud_is_exit_2(files, tmp_path, capsys):
    d, tdir, raw, _ = files
    write_cloud_ply(tmp_path / "mm.ply", raw * 1000)
    assert main(["estimate", str(tmp_path / "mm.ply"), "-o", str(tmp_path / "p.json"),
                 "--templates-dir", str(tdir)]) == 2
    _one_error_line(capsys, "mm.ply", "millimetres")


def test_empty_tiny_nan_and_missing_clouds_are_exit_2(files, tmp_path, capsys):
    _, tdir, _, _ = files
    write_cloud_ply(tmp_path / "tiny.ply", np.random.default_rng(0).normal(size=(20, 3)))
    assert main(["estimate", str(tmp_path / "tiny.ply"), "-o", str(tmp_path / "p.json"), "--templates-dir", str(tdir)]) == 2
    _one_error_line(capsys, "tiny.ply", "only 20")
    write_cloud_ply(tmp_path / "nan.ply", np.full((2000, 3), np.nan))
    assert main(["estimate", str(tmp_path / "nan.ply"), "-o", str(tmp_path / "p.json"), "--templates-dir", str(tdir)]) == 2
    _one_error_line(capsys, "nan.ply")
    (tmp_path / "junk.ply").write_bytes(b"not a ply at all")
    assert main(["estimate", str(tmp_path / "junk.ply"), "-o", str(tmp_path / "p.json"), "--templates-dir", str(tdir)]) == 2
    _one_error_line(capsys, "junk.ply", "not a PLY")
    assert main(["estimate", str(tmp_path / "none.ply"), "-o", str(tmp_path / "p.json"), "--templates-dir", str(tdir)]) == 2
    _one_error_line(capsys, "none.ply")
    assert not (tmp_path / "p.json").exists()


def test_no_body_is_exit_2(files, tmp_path, capsys):
    _, tdir, _, _ = files
    rng = np.random.default_rng(1)
    bed = np.c_[rng.uniform(-0.35, 0.35, 6000), rng.uniform(-0.3, 0.3, 6000), rng.normal(0, 0.002, 6000)]
    write_cloud_ply(tmp_path / "bed.ply", bed)
    assert main(["estimate", str(tmp_path / "bed.ply"), "-o", str(tmp_path / "p.json"), "--templates-dir", str(tdir)]) == 2
    _one_error_line(capsys, "bed.ply", "body")


def test_missing_or_corrupt_template_is_exit_2(files, tmp_path, capsys):
    d, _, _, _ = files
    assert main(["estimate", str(d / "raw.ply"), "-o", str(tmp_path / "p.json"), "--templates-dir", str(tmp_path)]) == 2
    _one_error_line(capsys, "male.json")
    (tmp_path / "male.json").write_text("{ not json")
    assert main(["estimate", str(d / "raw.ply"), "-o", str(tmp_path / "p.json"), "--template", "male",
                 "--templates-dir", str(tmp_path)]) == 2
    _one_error_line(capsys, "male.json")


def test_not_converged_is_exit_3_with_the_reason_in_pose_json(files, tmp_path, capsys):
    d, _, _, _ = files
    # An egg-crate "template" (3 cm bumps every 5 cm): no pose or scale lays it on a chest.
    g = np.linspace(-0.12, 0.12, 60)
    X, Y = np.meshgrid(g, g)
    crate = np.c_[X.ravel(), Y.ravel(), 0.2 + 0.03 * np.sin(125 * X.ravel()) * np.sin(125 * Y.ravel())]
    tpl = sb.StandInTemplate(crate, crate[0], np.array([0, 0, 1.0]))
    _write_template(tmp_path, "male", tpl)
    rc = main(["estimate", str(d / "raw.ply"), "-o", str(tmp_path / "p.json"), "--template", "male",
               "--templates-dir", str(tmp_path), "--method", "paper"])
    assert rc == 3
    pose = json.loads((tmp_path / "p.json").read_text())
    assert pose["converged"] is False and "fitness" in pose["reason"]
    assert "not converged" in capsys.readouterr().err


def test_estimate_does_not_import_plotting_or_statistics_libraries(files, tmp_path):
    # A fresh interpreter, as the operator runs it: start-up is part of the command's time.
    # open3d's own Plotly viewer (dash, plotly) is deferred, and still works when asked for.
    import subprocess

    d, tdir, _, _ = files
    script = f"""
import sys
from echogui.cli import main
rc = main(["estimate", {str(d / "raw.ply")!r}, "-o", {str(tmp_path / "p.json")!r}, "--template", "male",
           "--templates-dir", {str(tdir)!r}, "--quiet"])
heavy = sorted(m for m in ("dash", "plotly", "matplotlib", "pandas", "pingouin", "PySide6", "pyvista")
               if m in sys.modules)
import numpy as np, open3d as o3d
fig = o3d.visualization.get_plotly_fig([o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.eye(3)))])
print(rc, ",".join(heavy) or "-", type(fig).__name__)
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["0", "-", "Figure"]
