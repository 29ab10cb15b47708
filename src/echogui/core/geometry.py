"""SE(3) helpers in the contract's naming.

`T_a_b` is a 4x4 homogeneous transform mapping coordinates in frame {b} into {a}, so
`x_B = T_B_C @ T_C_L @ p_L`. UR pose vectors are `[x, y, z, rx, ry, rz]` (metres,
axis-angle radians) as ur_rtde's `getActualTCPPose()` returns them.
Everything here is vectorised over leading dimensions.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

AXES = {
    "+x": (1.0, 0.0, 0.0), "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0), "-z": (0.0, 0.0, -1.0),
}


# The LiDAR angles used for calibration and sweeps (the contract's default sector): centred on
# theta = 180 deg, i.e. -x_L, which the mount points along the probe (devices/sim/mount.py).
SECTOR_DEG = (135.0, 225.0)


def parse_axis(name: str) -> np.ndarray:
    """'+y' -> (0, 1, 0). Raises ValueError naming the accepted values."""
    try:
        return np.array(AXES[name.strip()], dtype=float)
    except KeyError:
        raise ValueError(f"axis must be one of {' '.join(AXES)}, got {name!r}") from None


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Compose (..., 3, 3) rotations and (..., 3) translations into (..., 4, 4) transforms."""
    R = np.asarray(R, dtype=float)
    t = np.asarray(t, dtype=float)
    shape = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms without a general matrix inverse."""
    T = np.asarray(T, dtype=float)
    R = T[..., :3, :3]
    Rt = np.swapaxes(R, -1, -2)
    t = T[..., :3, 3]
    return make_T(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply one (4,4) transform to (N,3) points, or (N,4,4) transforms to (N,3) points pairwise."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(points, dtype=float)
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    return np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]


def pose_vector_to_T(pose: np.ndarray) -> np.ndarray:
    """UR pose vector(s) (..., 6) -> (..., 4, 4)."""
    pose = np.asarray(pose, dtype=float)
    flat = pose.reshape(-1, 6)
    R = Rotation.from_rotvec(flat[:, 3:]).as_matrix()
    return make_T(R, flat[:, :3]).reshape(pose.shape[:-1] + (4, 4))


def T_to_pose_vector(T: np.ndarray) -> np.ndarray:
    """(..., 4, 4) -> UR pose vector(s) (..., 6), rotation vector with angle in [0, pi]."""
    T = np.asarray(T, dtype=float)
    flat = T.reshape(-1, 4, 4)
    rv = Rotation.from_matrix(flat[:, :3, :3]).as_rotvec()
    return np.concatenate([flat[:, :3, 3], rv], axis=1).reshape(T.shape[:-2] + (6,))


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Geodesic angle of rotation matrices, degrees (robust near 0 and 180)."""
    return np.degrees(np.linalg.norm(Rotation.from_matrix(np.asarray(R)).as_rotvec(), axis=-1))


def polar_to_lidar_points(angle_deg: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """LiDAR polar returns -> p_L = (r cos θ, r sin θ, 0), shape (N, 3)."""
    a = np.radians(np.asarray(angle_deg, dtype=float))
    r = np.asarray(range_m, dtype=float)
    return np.stack([r * np.cos(a), r * np.sin(a), np.zeros_like(r)], axis=-1)


def sector_mask(angle_deg: np.ndarray, lo_deg: float = SECTOR_DEG[0], hi_deg: float = SECTOR_DEG[1]) -> np.ndarray:
    """True for angles inside [lo, hi] (degrees, taken modulo 360, so a sector may wrap past 0)."""
    a = np.mod(np.asarray(angle_deg, dtype=float), 360.0)
    lo = lo_deg % 360.0
    hi = hi_deg % 360.0
    if hi_deg - lo_deg >= 360.0:
        return np.ones(a.shape, dtype=bool)
    if lo <= hi:
        return (a >= lo) & (a <= hi)
    return (a >= lo) | (a <= hi)


def valid_return_mask(range_m: np.ndarray, min_m: float = 0.05, max_m: float = 12.0) -> np.ndarray:
    """A C1 return is usable when finite and inside the rated range (0 means no return)."""
    r = np.asarray(range_m, dtype=float)
    with np.errstate(invalid="ignore"):
        return np.isfinite(r) & (r >= min_m) & (r <= max_m)


def interpolate_poses(t_query: np.ndarray, t_stream: np.ndarray, T_stream: np.ndarray):
    """Pose at arbitrary times from a time-stamped pose stream.

    Translation is interpolated linearly and rotation spherically (slerp) between the two
    stream samples that bracket each query time. Queries outside the stream's time span are
    not extrapolated: they come back flagged invalid (their pose is the nearest end's), so a
    caller drops samples the robot did not record.

    Returns (T_query (N,4,4), valid (N,) bool).
    """
    tq = np.asarray(t_query, dtype=float)
    ts = np.asarray(t_stream, dtype=float)
    Ts = np.asarray(T_stream, dtype=float)
    if ts.ndim != 1 or Ts.shape != (ts.size, 4, 4):
        raise ValueError("t_stream must be (M,) and T_stream (M,4,4)")
    if ts.size == 0:
        raise ValueError("empty pose stream")
    if np.any(np.diff(ts) <= 0):
        raise ValueError("pose stream timestamps must be strictly increasing")
    # scipy gives scalar-last quaternions; slerp_stream takes scalar-first.
    Q = np.roll(Rotation.from_matrix(Ts[:, :3, :3]).as_quat(), 1, axis=1)
    T, valid = slerp_stream(tq, ts, Ts[:, :3, 3], Q)
    if ts.size == 1:
        valid &= tq == ts[0]
    return T, valid


def quat_to_R(q: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(N,4) scalar-first unit quaternions -> (N,3,3) (written into `out[..., :3, :3]` if given)."""
    R = np.empty((len(q), 3, 3)) if out is None else out
    # Blocks of rows: the nine strided column writes then stay in cache (for 10⁵ rows one
    # pass each over the whole array cost twice the time).
    block = 8192
    for a in range(0, len(q), block):
        qb, Rb = q[a:a + block], R[a:a + block]
        w, x, y, z = qb[:, 0], qb[:, 1], qb[:, 2], qb[:, 3]
        x2, y2, z2 = x + x, y + y, z + z
        xx, yy, zz = x * x2, y * y2, z * z2
        xy, xz, yz = x * y2, x * z2, y * z2
        wx, wy, wz = w * x2, w * y2, w * z2
        Rb[:, 0, 0] = 1 - (yy + zz)
        Rb[:, 0, 1] = xy - wz
        Rb[:, 0, 2] = xz + wy
        Rb[:, 1, 0] = xy + wz
        Rb[:, 1, 1] = 1 - (xx + zz)
        Rb[:, 1, 2] = yz - wx
        Rb[:, 2, 0] = xz - wy
        Rb[:, 2, 1] = yz + wx
        Rb[:, 2, 2] = 1 - (xx + yy)
    return R


def slerp_stream(tq, ts, P, Q):
    """Poses at times tq from a stream (ts (M,), positions P (M,3), unit quaternions Q (M,4)).

    Returns (T (N,4,4), valid (N,)); queries outside [ts[0], ts[-1]] get the nearest end's
    pose and valid=False. Slerp weights use w0 = cos(sθ) − cosθ·sin(sθ)/sinθ so only one
    sin/cos pair per query is evaluated.
    """
    tq = np.atleast_1d(np.asarray(tq, dtype=float))
    n = len(ts)
    if n == 0:
        raise ValueError("empty pose stream")
    valid = (tq >= ts[0]) & (tq <= ts[-1])
    N = len(tq)
    T = np.empty((N, 4, 4))
    if n == 1:
        T[:] = 0.0
        T[:, 3, 3] = 1.0
        quat_to_R(np.repeat(Q[:1], N, axis=0), T)
        T[:, :3, 3] = P[0]
        return T, valid
    idx = np.searchsorted(ts, tq, side="right") - 1
    np.clip(idx, 0, n - 2, out=idx)
    # Component-major (4,M)/(3,M) copies: gathers and arithmetic then run on contiguous rows.
    QT = np.ascontiguousarray(np.asarray(Q, dtype=float).T)
    PT = np.ascontiguousarray(np.asarray(P, dtype=float).T)
    # Each block of queries is assembled as 16 contiguous rows F (the flattened T, one
    # component per row) and transposed into T once. Writing T's 12 entries as strided
    # columns of the whole (N,4,4) array instead (12.8 MB for 10⁵) took most of the time.
    block = 8192
    F = np.empty((16, min(block, N)))
    F[12:15] = 0.0
    F[15] = 1.0
    for a in range(0, N, block):
        b = min(a + block, N)
        m = b - a
        i0 = idx[a:b]
        i1 = i0 + 1
        t0 = ts[i0]
        s = (tq[a:b] - t0) / (ts[i1] - t0)
        np.clip(s, 0.0, 1.0, out=s)
        q0 = QT.take(i0, axis=1)
        q1 = QT.take(i1, axis=1)
        dot = np.einsum("ij,ij->j", q0, q1)
        sign = np.where(dot < 0, -1.0, 1.0)  # shortest arc
        dot *= sign
        np.minimum(dot, 1.0, out=dot)
        theta = np.arccos(dot)
        sin_t = np.sqrt(1.0 - dot * dot)
        st = s * theta
        small = sin_t < 1e-9
        w1 = np.divide(np.sin(st), sin_t, out=s.copy(), where=~small)
        w0 = np.cos(st) - dot * w1
        w0[small] = 1.0 - s[small]
        w1 *= sign
        q = q0 * w0
        q += q1 * w1
        w, x, y, z = q
        x2, y2, z2 = x + x, y + y, z + z
        xx, yy, zz = x * x2, y * y2, z * z2
        xy, xz, yz = x * y2, x * z2, y * z2
        wx, wy, wz = w * x2, w * y2, w * z2
        Fm = F[:, :m]
        np.subtract(1.0, yy + zz, out=Fm[0])
        np.subtract(xy, wz, out=Fm[1])
        np.add(xz, wy, out=Fm[2])
        np.add(xy, wz, out=Fm[4])
        np.subtract(1.0, xx + zz, out=Fm[5])
        np.subtract(yz, wx, out=Fm[6])
        np.subtract(xz, wy, out=Fm[8])
        np.add(yz, wx, out=Fm[9])
        np.subtract(1.0, xx + yy, out=Fm[10])
        p0 = PT.take(i0, axis=1)
        p = PT.take(i1, axis=1)
        p -= p0
        p *= s
        p += p0
        Fm[3], Fm[7], Fm[11] = p
        T[a:b].reshape(m, 16)[...] = Fm.T
    return T, valid


def orthonormal_frame(z_axis: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """A rotation whose z column is `z_axis` and whose x column is `x_hint` projected on the
    plane normal to z (falls back to another axis when the hint is parallel to z)."""
    z = np.asarray(z_axis, dtype=float)
    z = z / np.linalg.norm(z)
    x = np.asarray(x_hint, dtype=float)
    x = x - z * (x @ z)
    if np.linalg.norm(x) < 1e-6:
        alt = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = alt - z * (alt @ z)
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)
