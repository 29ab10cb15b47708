"""What a widened patient lies on: a soft mattress the body sinks into, a pillow, arm boards.

All in the bed frame (the shipped bed's {P}: top surface z = 0, centred, +y towards the head)
unless said otherwise; metres.
- `soft_mattress`: the mattress top as a 1 cm height field that dips by the sink depth under
  the body's contact footprint and rises back over ~6 cm around it, with the shipped bed's
  rounded edges (r = 4 cm) and its sides down to its bottom.
- `pillow_mesh`: a soft, flat-topped block (a superellipsoid) under the head.
- `arm_board`: a padded board at mattress height under an arm that reaches beyond the
  mattress (clinical arm boards clip to the bed rail).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

MATTRESS_SIZE_M = (0.90, 2.00, 0.18)
MATTRESS_EDGE_RADIUS_M = 0.04
GRID_M = 0.01
SINK_FALLOFF_M = 0.06
CONTACT_HEIGHT_M = 0.004       # body vertices this close to the bed top are its footprint
PILLOW_HALF_SIZE_M = (0.27, 0.13)
ARM_BOARD_WIDTH_M = 0.16
ARM_BOARD_THICKNESS_M = 0.03


def _grid_faces(nx: int, ny: int, offset: int = 0) -> np.ndarray:
    idx = np.arange(nx * ny).reshape(nx, ny) + offset
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    return np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])


def _edge_drop(u: np.ndarray, half: float, r: float) -> np.ndarray:
    """How far the rounded edge lies below the flat top at coordinate u (|u| <= half)."""
    e = np.clip(np.abs(u) - (half - r), 0.0, r)
    return r - np.sqrt(np.maximum(r * r - e * e, 0.0))


def soft_mattress(contact_xy: np.ndarray, sink_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The mattress with a dip of `sink_m` under the footprint `contact_xy` (K, 2)."""
    w, length, thick = MATTRESS_SIZE_M
    xs = np.linspace(-w / 2, w / 2, int(round(w / GRID_M)) + 1)
    ys = np.linspace(-length / 2, length / 2, int(round(length / GRID_M)) + 1)
    foot = np.zeros((len(xs), len(ys)), bool)
    ix = np.clip(np.round((contact_xy[:, 0] + w / 2) / GRID_M).astype(int), 0, len(xs) - 1)
    iy = np.clip(np.round((contact_xy[:, 1] + length / 2) / GRID_M).astype(int), 0, len(ys) - 1)
    foot[ix, iy] = True
    # vertices of the contact patch lie ~1.3 cm apart: close the raster into one patch
    foot = ndimage.binary_closing(foot, structure=np.ones((3, 3)), iterations=2) | foot
    dist = ndimage.distance_transform_edt(~foot) * GRID_M
    s = np.clip(1.0 - dist / SINK_FALLOFF_M, 0.0, 1.0)
    dip = sink_m * s * s * (3.0 - 2.0 * s)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    r = MATTRESS_EDGE_RADIUS_M
    Z = -dip - np.maximum(_edge_drop(X, w / 2, r), _edge_drop(Y, length / 2, r))
    top = np.stack([X, Y, Z], -1).reshape(-1, 3)
    faces = [_grid_faces(len(xs), len(ys))]
    # Sides: the border of the top, walked round, joined to the same ring at the bottom.
    nx, ny = len(xs), len(ys)
    ring = np.concatenate([np.arange(ny), (np.arange(1, nx) * ny) + ny - 1,
                           (nx - 1) * ny + np.arange(ny - 2, -1, -1), np.arange(nx - 2, 0, -1) * ny])
    bottom = top[ring].copy()
    bottom[:, 2] = -thick
    n0, k = len(top), len(ring)
    i = np.arange(k)
    j = (i + 1) % k
    faces.append(np.concatenate([np.stack([ring[i], ring[j], n0 + j], 1), np.stack([ring[i], n0 + j, n0 + i], 1)]))
    return np.concatenate([top, bottom]), np.concatenate(faces)


def pillow_mesh(center_xy: tuple, top_z_m: float, resolution: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """A flat-topped pillow whose top is `top_z_m` above the bed, centred at (x, y)."""
    import open3d as o3d

    s = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    u = np.asarray(s.vertices, dtype=float)
    # superellipsoid: squarer in plan view, flat on top, so the head rests on a plane
    p = np.sign(u) * np.abs(u) ** np.array([0.35, 0.45, 0.3])
    a, b = PILLOW_HALF_SIZE_M
    v = p * [a, b, max(top_z_m, 0.01)] + [center_xy[0], center_xy[1], 0.0]
    return v, np.asarray(s.triangles, dtype=np.int64)


def arm_board(arm_xy: np.ndarray, top_z_m: float) -> tuple[np.ndarray, np.ndarray] | None:
    """A board under the part of an arm (its vertices' (x, y), bed frame) beyond the mattress
    edge, from 10 cm inside the edge to 5 cm past the arm; None when the arm is on the mattress."""
    half = MATTRESS_SIZE_M[0] / 2
    out = arm_xy[np.abs(arm_xy[:, 0]) > half - 0.01]
    if len(out) == 0:
        return None
    side = np.sign(out[:, 0].mean())
    centre = out.mean(axis=0)
    # along the arm: its principal direction over the part outside, pointing outwards
    d = np.linalg.svd(out - centre, full_matrices=False)[2][0]
    d = d * np.sign(d[0] * side) if abs(d[0]) > 1e-6 else np.array([side, 0.0])
    n = np.array([-d[1], d[0]])
    t_proj = (arm_xy - centre) @ d
    # from 10 cm inside the mattress edge (along the arm) to 5 cm past the arm's end
    t_edge = ((half - 0.10) * side - centre[0]) / d[0] if abs(d[0]) > 1e-6 else t_proj.min()
    t0, t1 = min(t_edge, t_proj.max()), t_proj.max() + 0.05
    w = ARM_BOARD_WIDTH_M / 2
    corners = [centre + d * t + n * s for t in (t0, t1) for s in (-w, w)]
    v = np.array([[c[0], c[1], z] for c in corners for z in (top_z_m - ARM_BOARD_THICKNESS_M, top_z_m)])
    # vertex k = 4 * (t index) + 2 * (side index) + (z index): the box_mesh ordering
    from echogui.devices.sim.scene import box_mesh

    _, f = box_mesh([0, 0, 0], [1, 1, 1])
    return v, f
