import numpy as np
import pytest

from echogui.core import io
from echogui.core.errors import InputError


def calib_arrays(K=3, n=30):
    return {
        "tcp_poses": np.broadcast_to(np.eye(4), (K, 4, 4)).copy(),
        "pose_index": np.repeat(np.arange(K, dtype=np.int32), n // K),
        "angle_deg": np.linspace(135, 225, n), "range_m": np.full(n, 0.3),
        "quality": np.full(n, 40, np.uint8),
    }


def test_good_capture_loads(tmp_path):
    io.save_npz_atomic(tmp_path / "c.npz", **calib_arrays())
    d = io.load_calibration_capture(tmp_path / "c.npz")
    assert d["tcp_poses"].shape == (3, 4, 4)


@pytest.mark.parametrize("change, message", [
    (lambda d: d.pop("range_m"), "missing the key 'range_m'"),
    (lambda d: d.update(angle_deg=d["angle_deg"].astype(np.int32)), "dtype int32"),
    (lambda d: d.update(range_m=np.full_like(d["range_m"], np.nan)), "no valid LiDAR return"),
    (lambda d: d.update(tcp_poses=np.full((3, 4, 4), np.nan)), "NaN"),
    (lambda d: d.update(pose_index=d["pose_index"] + 5), "outside 0..2"),
    (lambda d: d.update(quality=d["quality"][:-1]), "differ in length"),
    (lambda d: d.update(tcp_poses=np.zeros((3, 3, 3))), "shape"),
    (lambda d: d.update(tcp_poses=2 * d["tcp_poses"]), "not rigid"),
])
def test_bad_capture_explained(tmp_path, change, message):
    d = calib_arrays()
    change(d)
    io.save_npz_atomic(tmp_path / "c.npz", **d)
    with pytest.raises(InputError, match=message) as e:
        io.load_calibration_capture(tmp_path / "c.npz")
    assert "c.npz" in str(e.value)


def test_empty_and_truncated_and_pickled(tmp_path):
    io.save_npz_atomic(tmp_path / "empty.npz", **{k: v[:0] for k, v in calib_arrays().items()})
    with pytest.raises(InputError, match="empty"):
        io.load_calibration_capture(tmp_path / "empty.npz")
    data = (tmp_path / "empty.npz").read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[:40])
    with pytest.raises(InputError, match="not a complete .npz"):
        io.load_calibration_capture(tmp_path / "trunc.npz")
    d = calib_arrays()
    d["tcp_poses"] = np.array([object()], dtype=object)
    np.savez(tmp_path / "obj.npz", **d)
    with pytest.raises(InputError):
        io.load_calibration_capture(tmp_path / "obj.npz")
    with pytest.raises(InputError, match="no such"):
        io.load_sweep_capture(tmp_path / "nope.npz")


def test_cloud_ply_roundtrip_with_attributes(tmp_path):
    pts = np.random.default_rng(0).normal(size=(50, 3))
    io.write_cloud_ply(tmp_path / "a.ply", pts, attributes={"sweep_index": np.arange(50) % 2})
    back, attrs = io.read_cloud_ply(tmp_path / "a.ply")
    assert np.allclose(back, pts)
    assert attrs["sweep_index"].reshape(-1).tolist() == (np.arange(50) % 2).tolist()
    assert (tmp_path / "a.ply").read_bytes().startswith(b"ply\nformat binary_little_endian")


def test_cloud_with_nans_drops_them_and_says_so(tmp_path):
    pts = np.random.default_rng(0).normal(size=(10, 3))
    pts[3] = np.nan
    io.write_cloud_ply(tmp_path / "a.ply", pts)
    back, attrs = io.read_cloud_ply(tmp_path / "a.ply")
    assert len(back) == 9 and int(attrs["_dropped_nonfinite"][0]) == 1
    io.write_cloud_ply(tmp_path / "b.ply", np.full((5, 3), np.nan))
    with pytest.raises(InputError, match="NaN"):
        io.read_cloud_ply(tmp_path / "b.ply")


def _reflect(d):
    d["tcp_poses"][1, :3, 2] *= -1.0  # orthonormal but det -1: a mirror image, not a rotation


@pytest.mark.parametrize("change, message", [
    (_reflect, "reflection"),
    (lambda d: d["tcp_poses"].__setitem__((0, 0, 3), 1e9), "from the base"),
    (lambda d: d["tcp_poses"].__setitem__((0, 3, 0), 0.5), "not rigid"),
])
def test_robot_poses_must_be_proper_rotations_near_the_robot(tmp_path, change, message):
    d = calib_arrays()
    change(d)
    io.save_npz_atomic(tmp_path / "c.npz", **d)
    with pytest.raises(InputError, match=message):
        io.load_calibration_capture(tmp_path / "c.npz")


def test_a_sweep_index_other_than_the_two_sweeps_is_refused(tmp_path):
    m, n = 50, 100
    d = {"robot_t": np.linspace(0, 1, m), "robot_tcp_poses": np.broadcast_to(np.eye(4), (m, 4, 4)).copy(),
         "lidar_t": np.linspace(0, 1, n), "angle_deg": np.linspace(0, 359, n), "range_m": np.full(n, 0.4),
         "quality": np.full(n, 40, np.uint8), "sweep_index": np.zeros(n, np.int8)}
    d["sweep_index"][5] = 7
    io.save_npz_atomic(tmp_path / "s.npz", **d)
    with pytest.raises(InputError, match="'sweep_index' must be 0 or 1 .*found 7"):
        io.load_sweep_capture(tmp_path / "s.npz")


def test_an_npz_claiming_gigabytes_is_refused_before_it_is_inflated(tmp_path):
    import zipfile
    io.save_npz_atomic(tmp_path / "c.npz", **calib_arrays())
    data = bytearray((tmp_path / "c.npz").read_bytes())
    with zipfile.ZipFile(tmp_path / "c.npz") as z:
        infos = z.infolist()
    # Patch the central directory's uncompressed size of the first member to 8 GB - 1.
    cd = data.rfind(b"PK\x01\x02", 0, len(data))
    first = data.find(b"PK\x01\x02")
    assert first >= 0 and cd >= first and infos
    data[first + 24:first + 28] = (0xFFFFFFFE).to_bytes(4, "little")
    (tmp_path / "big.npz").write_bytes(bytes(data))
    with pytest.raises(InputError):
        io.load_calibration_capture(tmp_path / "big.npz")


@pytest.mark.parametrize("text, message", [
    ('{"n": ' + "9" * 5000 + "}", "not a valid"),
    ("[" * 100000 + "]" * 100000, "nested too deeply|not a valid"),
    ('{"a": 1', "not a valid"),
    ("[1, 2]", "must hold a JSON object"),
    (b"\xff\xfe{}", "not a valid"),
])
def test_json_that_python_cannot_or_should_not_parse_is_refused(tmp_path, text, message):
    p = tmp_path / "x.json"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(InputError, match=message):
        io.read_json(p)


def test_json_special_files_and_typed_fields(tmp_path):
    import os
    os.mkfifo(tmp_path / "fifo.json")
    with pytest.raises(InputError, match="not a regular file"):
        io.read_json(tmp_path / "fifo.json")
    d = {"a": 1.5, "b": True, "c": [1, 2], "big": 10 ** 30, "s": "x", "inf": float("inf")}
    assert io.typed(d, "a", "number", None) == 1.5 and io.typed(d, "zz", "int", None, default=3) == 3
    for key, kind in (("b", "number"), ("b", "int"), ("big", "int"), ("s", "list"), ("inf", "number"),
                      ("c", "dict"), ("a", "ints")):
        with pytest.raises(InputError, match=f"'{key}' must be"):
            io.typed(d, key, kind, tmp_path)
