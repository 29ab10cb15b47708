"""The one PLY reader: a file that is not what its header says is refused before any array
is made or Open3D runs, and nothing is printed on stderr."""

import os

import numpy as np
import pytest

from echogui.core import ply
from echogui.core.errors import InputError
from echogui.core.io import write_cloud_ply
from echogui.core.reconstruction import RawCloud, read_raw_cloud, write_raw_cloud


def _header(n_vertex, props=("double x", "double y", "double z"), faces=None, fmt="binary_little_endian"):
    lines = ["ply", f"format {fmt} 1.0", f"element vertex {n_vertex}", *[f"property {p}" for p in props]]
    if faces is not None:
        lines += [f"element face {faces}", "property list uchar int vertex_indices"]
    return ("\n".join(lines + ["end_header"]) + "\n").encode()


def _mesh_bytes(v, f):
    rec = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    rec["n"], rec["i"] = 3, f
    return _header(len(v), faces=len(f)) + np.asarray(v, "<f8").tobytes() + rec.tobytes()


TRI_V = np.array([[0.0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]])
PTS = np.random.default_rng(0).uniform(-0.5, 0.5, (100, 3))


@pytest.mark.parametrize("data, message", [
    (_header(100) + PTS.tobytes()[:1200], "truncated"),
    (_header(10 ** 12) + PTS.tobytes(), "claims 1000000000000"),
    (_header(-5) + PTS.tobytes(), "claims -5"),
    (_header("many") + PTS.tobytes(), "not an integer"),
    (_header(100) + PTS.tobytes() + b"junk", "more than the header"),
    (_header(2, props=("double a", "double b")) + b"\0" * 32, "no vertex element with x, y, z"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty double x\xff\nend_header\n", "not ASCII"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n" + b"property double x\n" * 9000, "end_header"),
    (b"PK\x03\x04 a zip", "not a PLY"),
    (_header(100) + (PTS + [1e9, 0, 0]).tobytes(), "from the origin"),
    (_header(3, props=("double x", "double y", "double z", "list uchar int bad")) + b"\0" * 80, "list"),
])
def test_a_cloud_that_is_not_what_its_header_says_is_refused(tmp_path, capfd, data, message):
    p = tmp_path / "c.ply"
    p.write_bytes(data)
    with pytest.raises(InputError, match=message):
        ply.read_cloud(p, "raw cloud")
    assert capfd.readouterr().err == ""  # nothing of the library's own on stderr


def test_a_mesh_face_index_past_the_vertex_table_is_refused(tmp_path):
    p = tmp_path / "m.ply"
    p.write_bytes(_mesh_bytes(TRI_V, [[0, 1, 10 ** 7]]))
    with pytest.raises(InputError, match="refers to vertex 10000000, but there are 3"):
        ply.read_mesh(p)
    p.write_bytes(_mesh_bytes(TRI_V, [[0, 1, -1]]))
    with pytest.raises(InputError, match="vertex -1"):
        ply.read_mesh(p)
    p.write_bytes(_mesh_bytes(TRI_V, [[0, 1, 2]]))
    v, f = ply.read_mesh(p)
    assert v.shape == (3, 3) and f.tolist() == [[0, 1, 2]] and f.dtype == np.int32


def test_truncated_faces_and_quads_are_refused(tmp_path):
    p = tmp_path / "m.ply"
    p.write_bytes(_mesh_bytes(TRI_V, [[0, 1, 2]] * 4)[:-20])
    with pytest.raises(InputError, match="truncated|readable"):
        ply.read_mesh(p)
    quad = _header(4, faces=1) + np.zeros((4, 3), "<f8").tobytes() + bytes([4]) + np.arange(4, dtype="<i4").tobytes()
    p.write_bytes(quad)
    with pytest.raises(InputError):
        ply.read_mesh(p)


def test_what_the_app_writes_reads_back_with_its_attributes_and_nonfinite_rows_dropped(tmp_path):
    pts = PTS.copy()
    pts[7] = np.nan
    n = len(pts)
    cloud = RawCloud(pts, (np.arange(n) % 2).astype(np.int8), np.linspace(0, 1, n), np.full(n, 180.0),
                     np.full(n, 0.3))
    write_raw_cloud(tmp_path / "raw.ply", cloud)
    back = read_raw_cloud(tmp_path / "raw.ply")
    assert len(back) == n - 1
    np.testing.assert_array_equal(back.points, np.delete(pts, 7, axis=0))
    np.testing.assert_array_equal(back.sweep_index, np.delete(cloud.sweep_index, 7))
    write_cloud_ply(tmp_path / "n.ply", PTS, normals=np.tile([0.0, 0.0, 1.0], (len(PTS), 1)))
    pts2, attrs = ply.read_cloud(tmp_path / "n.ply")
    assert attrs["normals"].shape == (100, 3)


def test_ascii_files_of_outside_tools_are_read_and_checked(tmp_path):
    p = tmp_path / "a.ply"
    rows = "\n".join(" ".join(f"{x:.6f}" for x in r) for r in PTS[:10])
    p.write_bytes(_header(10, props=("float x", "float y", "float z"), fmt="ascii") + rows.encode() + b"\n")
    pts, _ = ply.read_cloud(p)
    np.testing.assert_allclose(pts, PTS[:10], atol=1e-6)
    p.write_bytes(_header(10, props=("float x", "float y", "float z"), fmt="ascii") + rows.encode()[:40])
    with pytest.raises(InputError):
        ply.read_cloud(p)


def test_a_fifo_or_a_folder_is_refused_without_blocking(tmp_path):
    fifo = tmp_path / "fifo.ply"
    os.mkfifo(fifo)
    with pytest.raises(InputError, match="not a regular file"):
        ply.read_cloud(fifo)
    with pytest.raises(InputError, match="not a regular file"):
        ply.read_cloud(tmp_path)
    with pytest.raises(InputError, match="no such"):
        ply.read_cloud(tmp_path / "missing.ply")


def test_the_shipped_phantoms_and_templates_read_through_it():
    from echogui.core.phantoms import list_phantoms, load_phantom, load_template

    ph = load_phantom(list_phantoms()[0])
    assert ph.faces.max() < len(ph.vertices)
    t = load_template("male")
    assert len(t.points) == len(t.normals) > 1000
