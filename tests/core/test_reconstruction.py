import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from echogui.core import geometry as g
from echogui.core.reconstruction import ReconstructionParams, read_raw_cloud, reconstruct, write_raw_cloud

# A LiDAR mounted 8 cm beside the TCP, scan plane containing the tool z axis, -x_L along it.
T_C_L = g.make_T(Rotation.from_euler("xyz", [90, 0, -90], degrees=True).as_matrix() @
                 Rotation.from_euler("z", 180, degrees=True).as_matrix(), [0.08, 0.0, -0.02])

# A flat floor sloping 30 degrees along the sweep direction: a timing error moves points
# along the sweep, and on a slope that shows up as a height (plane offset) difference.
SLOPE = np.radians(30.0)
FLOOR_N = np.array([0.0, -np.sin(SLOPE), np.cos(SLOPE)])
FLOOR_D = 0.0  # n.x + d = 0


def sweep_capture(speed=0.05, length=0.2, robot_hz=500.0, lidar_hz=5000.0, height=0.4, seed=0):
    """Two sweeps in opposite directions over the floor, exact ranges (no noise)."""
    rng = np.random.default_rng(seed)
    R_tool = Rotation.from_euler("x", 180, degrees=True).as_matrix()  # tool z pointing down
    duration = length / speed
    robot_t, robot_T, lidar_t, angles, ranges, sweep_idx = [], [], [], [], [], []
    t_offset = 0.0
    for k, direction in enumerate((+1, -1)):
        y0 = -length / 2 * direction
        tr = t_offset + np.arange(0.0, duration + 1e-9, 1.0 / robot_hz)
        # timestamps with a little jitter, as a real 500 Hz stream has
        tr = tr + rng.uniform(-2e-4, 2e-4, tr.size)
        tr.sort()
        pos = np.stack([np.full(tr.size, 0.1), y0 + direction * speed * (tr - t_offset),
                        np.full(tr.size, height)], axis=1)
        robot_t.append(tr)
        robot_T.append(g.make_T(np.broadcast_to(R_tool, (tr.size, 3, 3)), pos))
        tl = np.arange(tr[0] + 0.01, tr[-1] - 0.01, 1.0 / lidar_hz)
        ang = np.mod(rng.uniform(0, 360) + 360.0 * 10.0 * (tl - tl[0]), 360.0)
        # exact LiDAR pose at each sample time (the motion is analytic)
        p_tcp = np.stack([np.full(tl.size, 0.1), y0 + direction * speed * (tl - t_offset),
                          np.full(tl.size, height)], axis=1)
        T_B_L = g.make_T(np.broadcast_to(R_tool, (tl.size, 3, 3)), p_tcp) @ T_C_L
        d_L = np.stack([np.cos(np.radians(ang)), np.sin(np.radians(ang)), np.zeros_like(ang)], 1)
        o = T_B_L[:, :3, 3]
        d = np.einsum("nij,nj->ni", T_B_L[:, :3, :3], d_L)
        denom = d @ FLOOR_N
        with np.errstate(divide="ignore", invalid="ignore"):
            r = -(o @ FLOOR_N + FLOOR_D) / denom
        r[~np.isfinite(r) | (r <= 0) | (r > 12)] = 0.0
        lidar_t.append(tl); angles.append(ang); ranges.append(r)
        sweep_idx.append(np.full(tl.size, k, np.int8))
        t_offset = tr[-1] + 0.5
    return {
        "robot_t": np.concatenate(robot_t), "robot_tcp_poses": np.concatenate(robot_T),
        "lidar_t": np.concatenate(lidar_t), "angle_deg": np.concatenate(angles),
        "range_m": np.concatenate(ranges),
        "quality": np.full(sum(a.size for a in angles), 47, np.uint8),
        "sweep_index": np.concatenate(sweep_idx),
    }


def plane_offset(points):
    return float(np.mean(points @ FLOOR_N + FLOOR_D))


def test_two_opposite_sweeps_land_on_one_plane():
    cap = sweep_capture()
    cloud = reconstruct(cap, T_C_L)
    assert len(cloud) > 1000
    d0 = plane_offset(cloud.points[cloud.sweep_index == 0])
    d1 = plane_offset(cloud.points[cloud.sweep_index == 1])
    assert abs(d0 - d1) < 0.5e-3  # the bound
    # and much tighter: exact data, so only interpolation error remains
    resid = np.abs(cloud.points @ FLOOR_N + FLOOR_D)
    assert resid.max() < 2e-5


def test_one_robot_tick_of_timing_error_is_visible():
    """The check above can fail: a 2 ms (one tick) shift separates the sweeps' planes."""
    cap = sweep_capture()
    cap["robot_t"] = cap["robot_t"] + 1.0 / 500.0
    cloud = reconstruct(cap, T_C_L)
    d0 = plane_offset(cloud.points[cloud.sweep_index == 0])
    d1 = plane_offset(cloud.points[cloud.sweep_index == 1])
    # 2 * v * dt * sin(slope) = 2 * 0.05 * 0.002 * 0.5 = 0.1 mm
    assert abs(d0 - d1) > 0.08e-3
    assert np.abs(cloud.points @ FLOOR_N + FLOOR_D).max() > 4e-5


def test_latency_parameter_compensates_a_known_delay():
    cap = sweep_capture()
    cap["lidar_t"] = cap["lidar_t"] + 0.004
    cloud = reconstruct(cap, T_C_L, ReconstructionParams(latency_s=0.004))
    assert np.abs(cloud.points @ FLOOR_N + FLOOR_D).max() < 2e-5


def test_drops_invalid_and_out_of_sector_and_out_of_time():
    cap = sweep_capture()
    cap["range_m"][:100] = np.nan
    cap["lidar_t"][-50:] += 100.0  # after the robot stream ended
    cloud = reconstruct(cap, T_C_L)
    c = cloud.counts
    assert c["no_return"] >= 100
    assert c["outside_robot_time"] > 0
    assert c["points"] + c["no_return"] + c["outside_sector"] + c["outside_robot_time"] == c["samples"]
    assert np.all(g.sector_mask(cloud.angle_deg))
    assert np.all(np.isfinite(cloud.points))


def test_raw_cloud_ply_roundtrip(tmp_path):
    cloud = reconstruct(sweep_capture(), T_C_L)
    write_raw_cloud(tmp_path / "raw.ply", cloud)
    back = read_raw_cloud(tmp_path / "raw.ply")
    assert np.allclose(back.points, cloud.points)
    assert np.array_equal(back.sweep_index, cloud.sweep_index)
    assert np.allclose(back.t, cloud.t)


@pytest.mark.parametrize("bad", ["empty", "text"])
def test_read_raw_cloud_rejects_bad_files(tmp_path, bad):
    from echogui.core.errors import InputError

    p = tmp_path / "raw.ply"
    p.write_bytes(b"" if bad == "empty" else b"hello world\n")
    with pytest.raises(InputError, match="raw.ply"):
        read_raw_cloud(p)


def test_samples_in_a_robot_stream_gap_are_refused_not_interpolated():
    from echogui.core.errors import InputError
    sw = sweep_capture()
    t = sw["robot_t"]
    # a 60 % gap of the first sweep: the states in it are gone
    s0 = t[t < t[0] + 4.0]
    cut = (t > s0[0] + 0.2 * (s0[-1] - s0[0])) & (t < s0[0] + 0.8 * (s0[-1] - s0[0]))
    gapped = dict(sw, robot_t=t[~cut], robot_tcp_poses=sw["robot_tcp_poses"][~cut])
    with pytest.raises(InputError, match="gaps of up to"):
        reconstruct(gapped, T_C_L)
    two = dict(sw, robot_t=t[[0, -1]], robot_tcp_poses=sw["robot_tcp_poses"][[0, -1]])
    with pytest.raises(InputError, match="gaps"):
        reconstruct(two, T_C_L)
    # a few short holes (a loaded host skipping ticks) only drop the samples inside them
    holes = np.zeros(t.size, bool)
    holes[100:160] = True  # 0.12 s
    cloud = reconstruct(dict(sw, robot_t=t[~holes], robot_tcp_poses=sw["robot_tcp_poses"][~holes]), T_C_L)
    assert 0 < cloud.counts["in_robot_gap"] < 0.05 * cloud.counts["samples"]
    assert len(cloud) == len(reconstruct(sw, T_C_L)) - cloud.counts["in_robot_gap"]
