"""The command line's shared path: outputs never land on an input, a special file or a
session's own files; OS errors are exit 2 with the path; every refusal one stderr line
(C-level output included: captured at the file descriptor)."""

import json
import os
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "gui"))
from gui_helpers import make_session  # noqa: E402
from echogui.cli import main  # noqa: E402
from echogui.core import io  # noqa: E402
from echogui.core.session import Session  # noqa: E402


def _one_line(capfd, *words) -> str:
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    for w in words:
        assert w in err[0], err[0]
    return err[0]


@pytest.fixture
def cloud(tmp_path):
    p = tmp_path / "raw.ply"
    io.write_cloud_ply(p, np.random.default_rng(0).uniform(-0.2, 0.2, (500, 3)))
    return p


@pytest.mark.parametrize("command", ["preprocess", "estimate"])
def test_an_output_onto_its_own_input_is_refused_and_the_input_kept(cloud, capfd, command):
    before = cloud.read_bytes()
    assert main([command, str(cloud), "-o", str(cloud)]) == 2
    _one_line(capfd, "overwrite the input")
    link = cloud.with_name("alias.ply")
    link.symlink_to(cloud)
    assert main([command, str(cloud), "-o", str(link)]) == 2
    _one_line(capfd, "overwrite the input")
    assert cloud.read_bytes() == before


def test_calibrate_and_reconstruct_refuse_their_inputs_as_output(tmp_path, capfd):
    p = tmp_path / "cap.npz"
    p.write_bytes(b"x")
    assert main(["calibrate", str(p), "-o", str(p)]) == 2
    _one_line(capfd, "overwrite the input")
    c = tmp_path / "cal.json"
    c.write_text("{}")
    assert main(["reconstruct", str(p), "--calibration", str(c), "-o", str(c)]) == 2
    _one_line(capfd, "overwrite the input")
    assert p.read_bytes() == b"x" and c.read_text() == "{}"


def test_a_fifo_as_output_or_input_is_refused_and_left_alone(tmp_path, cloud, capfd):
    fifo = tmp_path / "out.json"
    os.mkfifo(fifo)
    assert main(["estimate", str(cloud), "-o", str(fifo)]) == 2
    _one_line(capfd, "special file")
    assert fifo.is_fifo()
    assert main(["preprocess", str(fifo), "-o", str(tmp_path / "c.ply")]) == 2  # never blocks reading it
    _one_line(capfd, "not a regular file")


def test_an_os_error_while_writing_is_exit_2_with_the_path(tmp_path, capfd, monkeypatch):
    s = make_session(tmp_path / "sessions")

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", str(dst))

    monkeypatch.setattr(os, "replace", refuse)
    out = tmp_path / "export.zip"
    assert main(["session", "export", str(s.path), "-o", str(out)]) == 2
    _one_line(capfd, "Permission denied", str(out))


def test_an_axis_value_that_looks_like_an_option_is_accepted(tmp_path, capfd):
    missing = tmp_path / "missing.ply"
    assert main(["estimate", str(missing), "-o", str(tmp_path / "p.json"), "--anterior-axis", "-z",
                 "--head-axis", "+y"]) == 2
    _one_line(capfd, "missing.ply", "no such")  # got past argparse: the axis was taken


def test_truncated_cloud_is_one_line_not_zero_filled_points(cloud, tmp_path, capfd):
    half = tmp_path / "half.ply"
    data = cloud.read_bytes()
    half.write_bytes(data[: len(data) // 2])
    assert main(["estimate", str(half), "-o", str(tmp_path / "p.json")]) == 2
    _one_line(capfd, "half.ply", "truncated")
    assert not (tmp_path / "p.json").exists()


def test_export_takes_only_the_listed_files_and_never_writes_into_the_session(tmp_path, capfd):
    s = make_session(tmp_path / "sessions")
    secret = tmp_path / "secret.txt"
    secret.write_text("a system file")
    (s.path / "raw.ply").rename(s.path / "raw.real")
    (s.path / "raw.ply").symlink_to(secret)
    (s.path / "notes.txt").symlink_to(secret)
    manifest = (s.path / "session.json").read_bytes()
    assert main(["session", "export", str(s.path), "-o", str(s.path / "session.json")]) == 2
    _one_line(capfd)
    assert (s.path / "session.json").read_bytes() == manifest
    (s.path / "raw.ply").unlink()
    (s.path / "raw.real").rename(s.path / "raw.ply")
    out = tmp_path / "s.zip"
    assert main(["session", "export", str(s.path), "-o", str(out)]) == 0
    names = {Path(n).name for n in zipfile.ZipFile(out).namelist()}
    assert "notes.txt" not in names and {"session.json", "raw.ply", "pose.json", "sweeps.npz"} <= names
    for info in zipfile.ZipFile(out).infolist():
        assert b"a system file" not in zipfile.ZipFile(out).read(info)


def test_a_failed_reprocess_leaves_the_session_as_it_was(tmp_path, capfd, monkeypatch):
    from echogui.core import estimate as est
    from echogui.core.errors import InputError
    s = make_session(tmp_path / "sessions")
    cal = tmp_path / "cal.json"
    _write_calibration(cal)
    before = {p.name: p.read_bytes() for p in s.path.iterdir()}

    def fail(*a, **k):
        raise InputError("the estimate failed after the raw cloud was rebuilt")

    monkeypatch.setattr(est, "estimate", fail)
    assert main(["session", "reprocess", str(s.path), "--calibration", str(cal)]) == 2
    _one_line(capfd, "failed")
    assert {p.name: p.read_bytes() for p in s.path.iterdir()} == before
    Session.open(s.path)


def _write_calibration(path):
    from echogui.core.geometry import make_T
    T = make_T(np.eye(3), [0.0, 0.05, 0.0])
    d = {"T_C_L": T.tolist(), "rotvec_rad": [0.0, 0.0, 0.0], "translation_m": [0.0, 0.05, 0.0],
         "plane_normal_B": [0.0, 0.0, 1.0], "plane_offset_m": 0.0, "per_pose_rms_m": [0.001],
         "overall_rms_m": 0.001, "sigma_translation_m": [1e-4] * 3, "sigma_rotation_deg": [0.01] * 3,
         "n_poses_used": 1, "n_inliers": 10, "degeneracy": {}, "created_utc": "2024-01-01T00:00:00Z"}
    path.write_text(json.dumps(d))


def test_a_session_with_a_nan_probe_point_does_not_open(tmp_path, capfd):
    s = make_session(tmp_path / "sessions")
    pose = json.loads(s.file("pose").read_text())
    pose["probe_point_m"][0] = float("nan")
    io.write_json_atomic(s.file("pose"), pose)
    s._record("pose")
    assert main(["session", "open", str(s.path)]) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "probe_point_m" in err[0]


@pytest.mark.parametrize("change, word", [
    (lambda c: c.__setitem__("sweep_index", np.where(np.arange(len(c["sweep_index"])) == 3, 7,
                                                     c["sweep_index"]).astype(np.int8)), "sweep_index"),
    (lambda c: c.update(robot_t=c["robot_t"][[0, -1]], robot_tcp_poses=c["robot_tcp_poses"][[0, -1]]), "gaps"),
    (lambda c: c.update(robot_t=c["robot_t"][_gap(c)], robot_tcp_poses=c["robot_tcp_poses"][_gap(c)]), "gaps"),
    (lambda c: c["robot_tcp_poses"].__setitem__((slice(None), 0, 3), 1e9), "from the base"),
])
def test_reconstruct_refuses_captures_that_would_give_a_wrong_cloud(tmp_path, capfd, change, word):
    from gui_helpers import sweep_capture
    c = sweep_capture()
    change(c)
    io.save_npz_atomic(tmp_path / "sweeps.npz", **c)
    _write_calibration(tmp_path / "cal.json")
    assert main(["reconstruct", str(tmp_path / "sweeps.npz"), "--calibration", str(tmp_path / "cal.json"),
                 "-o", str(tmp_path / "raw.ply")]) == 2
    _one_line(capfd, "sweeps.npz", word)
    assert not (tmp_path / "raw.ply").exists()


def _gap(c):
    t = c["robot_t"]
    return ~((t > t[0] + 0.2 * (t[-1] - t[0])) & (t < t[0] + 0.8 * (t[-1] - t[0])))


def test_reconstruct_refuses_a_calibration_100_m_off(tmp_path, capfd):
    from gui_helpers import sweep_capture
    io.save_npz_atomic(tmp_path / "sweeps.npz", **sweep_capture())
    _write_calibration(tmp_path / "cal.json")
    d = json.loads((tmp_path / "cal.json").read_text())
    d["T_C_L"][0][3] = d["translation_m"][0] = 100.0
    (tmp_path / "cal.json").write_text(json.dumps(d))
    assert main(["reconstruct", str(tmp_path / "sweeps.npz"), "--calibration", str(tmp_path / "cal.json"),
                 "-o", str(tmp_path / "raw.ply")]) == 2
    _one_line(capfd, "cal.json", "100 m")


TRIAL = "s1,1,0.1,0.2,0.3,0,0,1,0.11,0.2,0.3\n"
HEAD = "subject,trial,probe_x_m,probe_y_m,probe_z_m,normal_x,normal_y,normal_z,marker_x_m,marker_y_m,marker_z_m\n"


@pytest.mark.parametrize("body, word", [
    (TRIAL.replace("s1", "s\x001"), "NUL"),
    (TRIAL.replace("s1", "s" * 131_100), "field"),
    (TRIAL.replace("0.1,0.2,0.3,0", "1e308,0.2,0.3,0", 1), "more than 100 m"),
    (TRIAL.replace(",0,0,1,", ",1e-300,0,0,", 1), "normal"),
])
def test_evaluate_trials_refuses_what_would_crash_or_print_inf(tmp_path, capfd, body, word):
    p = tmp_path / "t.csv"
    p.write_text(HEAD + TRIAL + body)
    assert main(["evaluate-trials", str(p), "-o", str(tmp_path / "report")]) == 2
    _one_line(capfd, "t.csv", word)


def test_evaluate_trials_writes_formulas_as_text(tmp_path, capfd):
    p = tmp_path / "t.csv"
    rows = [TRIAL.replace("s1", "=cmd|' /C calc'!A0"), TRIAL.replace("s1", "=cmd|' /C calc'!A0").replace(",1,", ",2,"),
            TRIAL.replace("s1", "@SUM(1)"), TRIAL.replace("s1", "@SUM(1)").replace(",1,", ",2,")]
    p.write_text(HEAD + "".join(rows))
    assert main(["evaluate-trials", str(p), "-o", str(tmp_path / "report")]) == 0
    for name in ("trials.csv", "subjects.csv"):
        cells = [line.split(",")[0] for line in (tmp_path / "report" / name).read_text().splitlines()[1:]]
        assert cells and all(c.lstrip('"').startswith("'") for c in cells), cells
    capfd.readouterr()
    p.rename(tmp_path / "trials.csv")
    assert main(["evaluate-trials", str(tmp_path / "trials.csv"), "-o", str(tmp_path)]) == 2
    _one_line(capfd, "overwrite the input")


@pytest.mark.parametrize("argv", [
    ["calibrate", "{cap}", "-o", "{out}/CALIBRATION.json"],
    ["reconstruct", "{cap}", "--calibration", "{cal}", "-o", "{out}/raw.ply"],
    ["preprocess", "{cloud}", "-o", "{out}/clean.ply"],
    ["estimate", "{cloud}", "-o", "{out}/pose.json"],
    ["evaluate-surface", "{cloud}", "{cloud}", "-o", "{out}/metrics.json"],
    ["evaluate-trials", "{csv}", "-o", "{out}/report"],
    ["simulate", "sweeps", "-o", "{out}/capture.npz"],
    ["session", "export", "{session}", "-o", "{out}/s.zip"],
    ["exam", "-o", "{out}/exam"],
], ids=lambda a: " ".join(a[:2]))
def test_every_output_that_cannot_be_written_is_one_line_before_any_work(tmp_path, capfd, cloud, argv):
    """An output under a path that is not a folder (what a read-only or missing folder is to a
    user who is not root): exit 2, one line naming it, and nothing started (no world, no
    capture, no partial file)."""
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where a folder should be")
    names = {"cap": tmp_path / "cap.npz", "cal": tmp_path / "cal.json", "cloud": cloud,
             "csv": tmp_path / "t.csv", "session": make_session(tmp_path / "sessions").path, "out": blocker}
    names["cap"].write_bytes(b"x")
    _write_calibration(names["cal"])
    names["csv"].write_text(HEAD + TRIAL)
    assert main([a.format(**{k: str(v) for k, v in names.items()}) for a in argv]) == 2
    _one_line(capfd, "not-a-folder")
    assert blocker.read_text() == "a file where a folder should be"
