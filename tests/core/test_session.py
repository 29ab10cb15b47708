import json

import numpy as np
import pytest

from echogui.core.errors import InputError
from echogui.core.reconstruction import RawCloud
from echogui.core.session import Session


def sweeps_arrays(n=100, m=50):
    return {
        "robot_t": np.linspace(0, 1, m), "robot_tcp_poses": np.broadcast_to(np.eye(4), (m, 4, 4)).copy(),
        "lidar_t": np.linspace(0, 1, n), "angle_deg": np.linspace(0, 359, n),
        "range_m": np.full(n, 0.4), "quality": np.full(n, 40, np.uint8),
        "sweep_index": np.zeros(n, np.int8),
    }


def test_create_save_reopen(tmp_path):
    s = Session.create(tmp_path, name="bed 3")
    assert s.path.parent == tmp_path and "bed-3" in s.path.name
    s.save_sweep_capture(sweeps_arrays(), complete=False)
    s.save_raw_cloud(RawCloud(np.random.default_rng(0).normal(size=(20, 3)), np.zeros(20, np.int8),
                              np.zeros(20), np.zeros(20), np.zeros(20)))
    s.save_marker([0.1, 0.2, 0.3])
    s.log_event("sweeps aborted", reason="operator")
    back = Session.open(s.path)
    assert back.entry("sweeps")["complete"] is False
    assert back.entry("sweeps")["samples"] == 100
    assert np.allclose(back.load_marker(), [0.1, 0.2, 0.3])
    assert len(back.load_raw_cloud()) == 20
    assert back.manifest["events"][-1]["reason"] == "operator"
    text = back.summary()
    assert "sweeps" in text and "raw_cloud" in text


def test_saves_are_atomic_no_temp_files_left(tmp_path):
    s = Session.create(tmp_path)
    for _ in range(3):
        s.save_sweep_capture(sweeps_arrays(), complete=False)
    assert sorted(p.name for p in s.path.iterdir()) == ["session.json", "sweeps.npz"]


def test_two_sessions_in_the_same_second_get_distinct_folders(tmp_path):
    a = Session.create(tmp_path, name="x")
    b = Session.create(tmp_path, name="x")
    assert a.path != b.path


@pytest.mark.parametrize("damage, message", [
    ("manifest_garbage", "not a valid session manifest"),
    ("manifest_missing", "no such session manifest"),
    ("wrong_format", "not an echogui session"),
    ("future_version", "unsupported session version"),
    ("file_missing", "missing"),
    ("file_truncated", "checksum"),
])
def test_broken_sessions_are_explained(tmp_path, damage, message):
    s = Session.create(tmp_path)
    s.save_sweep_capture(sweeps_arrays())
    man = s.path / "session.json"
    if damage == "manifest_garbage":
        man.write_bytes(b"{\x00\xff not json")
    elif damage == "manifest_missing":
        man.unlink()
    elif damage in ("wrong_format", "future_version"):
        d = json.loads(man.read_text())
        d["format" if damage == "wrong_format" else "version"] = "x" if damage == "wrong_format" else 99
        man.write_text(json.dumps(d))
    elif damage == "file_missing":
        (s.path / "sweeps.npz").unlink()
    elif damage == "file_truncated":
        data = (s.path / "sweeps.npz").read_bytes()
        (s.path / "sweeps.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match=message):
        Session.open(s.path)


def test_lenient_open_keeps_the_good_files(tmp_path):
    s = Session.create(tmp_path)
    s.save_sweep_capture(sweeps_arrays())
    s.save_marker([1.0, 2.0, 3.0])
    (s.path / "sweeps.npz").write_bytes(b"PK\x03\x04broken")
    back = Session.open(s.path, strict=False)
    assert not back.has("sweeps") and back.has("marker")
    assert len(back.problems) == 1 and "sweeps.npz" in back.problems[0]
    assert "PROBLEM" in back.summary()


def test_corrupt_npz_without_checksum_is_still_caught(tmp_path):
    s = Session.create(tmp_path)
    s.save_sweep_capture(sweeps_arrays())
    s.manifest["files"]["sweeps"].pop("sha256")
    s._write_manifest()
    (s.path / "sweeps.npz").write_bytes(b"PK\x03\x04broken")
    with pytest.raises(InputError, match="sweeps.npz"):
        Session.open(s.path)


# ---------------------------------------------------------------- hostile and clumsy edits
def _manifest(s):
    return json.loads((s.path / "session.json").read_text())


def _write_manifest(s, d):
    (s.path / "session.json").write_text(json.dumps(d))


@pytest.mark.parametrize("entry", ["sweeps.npz", None, ["sweeps.npz"], 5])
def test_a_files_entry_that_is_not_an_object_is_refused(tmp_path, entry):
    s = Session.create(tmp_path)
    s.save_sweep_capture(sweeps_arrays())
    d = _manifest(s)
    d["files"]["sweeps"] = entry
    _write_manifest(s, d)
    for strict in (True, False):
        with pytest.raises(InputError, match="must be an object"):
            Session.open(s.path, strict=strict)


@pytest.mark.parametrize("field, value", [("events", "x"), ("events", [1, 2]), ("name", 5), ("meta", [])])
def test_manifest_fields_of_the_wrong_type_are_refused(tmp_path, field, value):
    s = Session.create(tmp_path)
    d = _manifest(s)
    d[field] = value
    _write_manifest(s, d)
    with pytest.raises(InputError, match=field):
        Session.open(s.path)


def test_a_listed_file_that_is_a_symlink_out_of_the_folder_is_refused_and_never_exported(tmp_path):
    outside = tmp_path / "secret.txt"
    outside.write_text("not the session's")
    s = Session.create(tmp_path / "s")
    s.save_marker([0.1, 0.2, 0.3])
    (s.path / "marker.json").unlink()
    (s.path / "marker.json").symlink_to(outside)
    with pytest.raises(InputError, match="symbolic link"):
        Session.open(s.path)
    back = Session.open(s.path, strict=False)
    assert outside not in [p.resolve() for p in back.export_files()]
    assert (s.path / "session.json") in back.export_files()


def test_a_missing_or_malformed_checksum_is_a_problem_not_a_skipped_check(tmp_path):
    s = Session.create(tmp_path)
    s.save_marker([0.1, 0.2, 0.3])
    for value in (None, "", "abc", 12):
        d = _manifest(s)
        if value is None:
            d["files"]["marker"].pop("sha256")
        else:
            d["files"]["marker"]["sha256"] = value
        _write_manifest(s, d)
        with pytest.raises(InputError, match="no valid sha256"):
            Session.open(s.path)


@pytest.mark.parametrize("change, message", [
    (lambda p: p.update(probe_point_m=[float("nan"), 0.2, 0.3]), "probe_point_m"),
    (lambda p: p.update(probe_normal=[0.0, 0.0, 0.0]), "not a unit vector"),
    (lambda p: p.update(probe_point_m=[1e9, 0.0, 0.0]), "from the robot base"),
    (lambda p: p.update(probe_pose=(2 * np.eye(4)).tolist()), "not a rigid"),
    (lambda p: p.update(converged="yes"), "converged"),
    (lambda p: p.update(template=3), "template"),
    (lambda p: p.update(probe_point_m="here"), "probe_point_m"),
])
def test_a_pose_the_app_could_move_to_wrongly_does_not_open(tmp_path, change, message):
    from echogui.core import io
    s = Session.create(tmp_path)
    pose = {"probe_point_m": [0.05, 0.2, 0.3], "probe_normal": [0.0, 0.0, 1.0],
            "probe_pose": np.diag([1.0, -1.0, -1.0, 1.0]).tolist(), "template": "male", "scale": 1.0,
            "fitness": 0.9, "inlier_rmse_m": 0.004, "converged": True, "elapsed_s": 1.0}
    s.save_pose(pose)
    Session.open(s.path)
    change(pose)
    io.write_json_atomic(s.file("pose"), pose)
    s._record("pose")  # a consistent checksum: the content itself must be refused
    with pytest.raises(InputError, match=message):
        Session.open(s.path)


def test_a_batch_is_all_or_nothing(tmp_path):
    s = Session.create(tmp_path)
    s.save_marker([0.1, 0.2, 0.3])
    before = {p.name: p.read_bytes() for p in s.path.iterdir()}
    with pytest.raises(RuntimeError):
        with s.batch():
            s.save_marker([9.0, 9.0, 9.0])
            s.save_raw_cloud(RawCloud(np.zeros((5, 3)), np.zeros(5, np.int8), np.zeros(5), np.zeros(5),
                                      np.zeros(5)))
            raise RuntimeError("the estimate failed after the cloud was made")
    assert {p.name: p.read_bytes() for p in s.path.iterdir()} == before
    assert not s.has("raw_cloud")
    with s.batch():
        s.save_marker([4.0, 5.0, 6.0])
        s.log_event("edited")
    back = Session.open(s.path)
    assert back.load_marker().tolist() == [4.0, 5.0, 6.0] and back.manifest["events"][-1]["message"] == "edited"


def test_a_file_left_out_at_open_stays_in_the_manifest_after_a_later_save(tmp_path):
    s = Session.create(tmp_path)
    s.save_sweep_capture(sweeps_arrays())
    (s.path / "sweeps.npz").write_bytes(b"PK\x03\x04broken")
    back = Session.open(s.path, strict=False)
    back.save_marker([0.1, 0.2, 0.3])
    assert "sweeps" in _manifest(s)["files"]  # still listed: the operator can see what was there
