"""Session folders for GUI tests, written with core.session so they are what the app writes."""

from __future__ import annotations

import numpy as np

from echogui.core.geometry import make_T
from echogui.core.reconstruction import RawCloud
from echogui.core.session import Session


def known_cloud(n_side: int = 30) -> np.ndarray:
    """A chest-like cap on a grid (metres, {B}): 1 cm spacing, highest at the middle."""
    g = (np.arange(n_side) - (n_side - 1) / 2) * 0.01
    x, y = np.meshgrid(g, g + 0.2)
    z = 0.25 + 0.05 * np.exp(-(x**2 + (y - 0.2) ** 2) / 0.02)
    return np.c_[x.ravel(), y.ravel(), z.ravel()]


def calibration_capture(K: int = 4, per_pose: int = 50) -> dict:
    T = np.repeat(np.eye(4)[None], K, axis=0)
    T[:, 2, 3] = 0.4 + 0.01 * np.arange(K)
    n = K * per_pose
    return {"tcp_poses": T, "pose_index": np.repeat(np.arange(K), per_pose).astype(np.int32),
            "angle_deg": np.tile(np.linspace(140, 220, per_pose), K), "range_m": np.full(n, 0.35),
            "quality": np.full(n, 40, np.uint8)}


def sweep_capture(m: int = 200, n: int = 1000) -> dict:
    robot_t = np.linspace(0.0, 4.0, m)
    T = np.repeat(np.eye(4)[None], m, axis=0)
    T[:, 1, 3] = np.linspace(-0.1, 0.3, m)
    T[:, 2, 3] = 0.5
    return {"robot_t": robot_t, "robot_tcp_poses": T, "lidar_t": np.linspace(0.1, 3.9, n),
            "angle_deg": np.tile(np.linspace(140, 220, 100), n // 100), "range_m": np.full(n, 0.3),
            "quality": np.full(n, 40, np.uint8), "sweep_index": (np.arange(n) >= n // 2).astype(np.int8)}


def pose_dict(point=(0.05, 0.2, 0.3), normal=(0.0, 0.0, 1.0)) -> dict:
    n = np.asarray(normal, float)
    R = np.diag([1.0, -1.0, -1.0])  # z axis into the body along -normal
    return {"probe_point_m": list(point), "probe_normal": list(n), "probe_pose": make_T(R, np.asarray(point)).tolist(),
            "template": "male", "scale": 1.0, "fitness": 0.93, "inlier_rmse_m": 0.004, "converged": True,
            "elapsed_s": 12.5}


def make_session(parent, points: np.ndarray | None = None, with_pose: bool = True) -> Session:
    s = Session.create(parent, name="test")
    s.save_calibration_capture(calibration_capture())
    s.save_sweep_capture(sweep_capture(), complete=True)
    pts = known_cloud() if points is None else points
    n = len(pts)
    s.save_raw_cloud(RawCloud(pts, np.zeros(n, np.int8), np.linspace(0, 1, n), np.full(n, 180.0), np.full(n, 0.3)))
    if with_pose:
        s.save_pose(pose_dict())
    return s


def simulated_session(parent, seed: int | None = None) -> Session:
    """A session from the offline simulator's sweeps over the stand-in body (raw cloud made with
    the true extrinsics), for pages that need a realistic cloud."""
    from echogui.core.reconstruction import ReconstructionParams, reconstruct
    from echogui.devices.sim.capture import SimOptions, simulate_sweeps

    s = Session.create(parent, name="simulated")
    sweeps, truth = simulate_sweeps(SimOptions() if seed is None else SimOptions(seed=seed))
    s.save_sweep_capture(sweeps, complete=True)
    s.save_raw_cloud(reconstruct(sweeps, np.asarray(truth["T_C_L"], float), ReconstructionParams()))
    return s
