"""The 3D view's layers as pyvista meshes, with their colours: each builder returns what to draw
(a list of `Glyph`: name suffix, mesh, style) and the view adds it to the scene as it is."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyvista as pv

from echogui.core.geometry import SECTOR_DEG

COLOURS = {
    "bed": "#9aa5b1",
    "safety_plane": "#e8a33d",
    "tcp": "#222222",
    "scan_plane": "#3d8be8",
    "live": "#2f9e44",
    "raw": "#5c7cfa",
    "preprocessed": "#12b886",
    "aligned_template": "#f76707",
    "shape_model": "#7048e8",
    "probe_point": "#e03131",
    "probe_normal": "#e03131",
    "marker": "#be4bdb",
    "calibration_lines": "#f03e3e",
    "calibration_set_aside": "#868e96",  # returns the fit took for other surfaces
    "path_ok": "#2f9e44",
    "path_bad": "#e03131",
    "precontact": "#fab005",
}
AXIS_COLOURS = ("#e03131", "#2f9e44", "#1c7ed6")  # x, y, z


@dataclass
class Glyph:
    suffix: str  # added to the layer's name: one actor per glyph
    mesh: pv.PolyData
    style: dict = field(default_factory=dict)  # pyvista add_mesh keywords: color, line_width, opacity


def segments(starts: np.ndarray, ends: np.ndarray) -> pv.PolyData:
    starts = np.asarray(starts, float).reshape(-1, 3)
    ends = np.asarray(ends, float).reshape(-1, 3)
    pts = np.empty((2 * len(starts), 3))
    pts[0::2], pts[1::2] = starts, ends
    return pv.line_segments_from_points(pts)


def triangle_mesh(vertices: np.ndarray, faces: np.ndarray) -> pv.PolyData:
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    cells = np.hstack([np.full((len(f), 1), 3), f]).ravel()
    return pv.PolyData(np.asarray(vertices, float), cells)


def bed(vertices: np.ndarray | None = None, faces: np.ndarray | None = None,
        bounds_m: tuple | None = None) -> pv.PolyData:
    """The bed's mesh, or a box standing in for it."""
    if vertices is not None and faces is not None:
        return triangle_mesh(vertices, faces)
    return pv.Box(bounds=bounds_m or (-0.45, 0.45, -1.0, 1.0, -0.18, 0.0))


def plane_grid(point_m: np.ndarray, normal: np.ndarray, size_m: float = 1.2) -> pv.PolyData:
    """A grid of lines rather than a translucent sheet: it shows the plane without hiding what is
    behind it, and stays in the opaque (cheap) render pass."""
    plane = pv.Plane(center=np.asarray(point_m, float), direction=np.asarray(normal, float), i_size=size_m,
                     j_size=size_m, i_resolution=8, j_resolution=8)
    return plane.extract_all_edges()


def frame_axes(length_m: float = 0.06, line_width: float = 3.0) -> list[Glyph]:
    """x, y, z axes of a frame, in that frame (the view places them by a user matrix)."""
    return [Glyph(f"_{i}", segments(np.zeros(3), length_m * np.eye(3)[i]), {"color": c, "line_width": line_width})
            for i, c in enumerate(AXIS_COLOURS)]


def scan_fan(sector_deg: tuple[float, float] = SECTOR_DEG, range_m: float = 0.5, n: int = 24) -> pv.PolyData:
    """The LiDAR's scan sector as a fan of edges in {L}: rays from the origin in the x-y plane."""
    th = np.deg2rad(np.linspace(sector_deg[0], sector_deg[1], n))
    pts_L = np.vstack([[0, 0, 0], np.c_[range_m * np.cos(th), range_m * np.sin(th), np.zeros_like(th)]])
    tris = np.hstack([np.full((n - 1, 1), 3), np.zeros((n - 1, 1), int),
                      np.arange(1, n)[:, None], np.arange(2, n + 1)[:, None]]).ravel()
    return pv.PolyData(pts_L, tris).extract_all_edges()


def sweep_paths(paths: list[tuple[np.ndarray, np.ndarray, bool]]) -> list[Glyph]:
    """Planned sweeps as (start_xyz, end_xyz, approved): a line and a ball at the start, green
    if approved, red if not."""
    out = []
    for i, (a, b, ok) in enumerate(paths):
        colour = COLOURS["path_ok" if ok else "path_bad"]
        out += [Glyph(f"_{i}", segments(a, b), {"color": colour, "line_width": 5}),
                Glyph(f"_s{i}", pv.Sphere(radius=0.008, center=np.asarray(a, float)), {"color": colour})]
    return out


def probe_pose(point_m: np.ndarray, normal: np.ndarray, T_B_probe: np.ndarray | None = None,
               precontact_m: np.ndarray | None = None, arrow_m: float = 0.08) -> list[Glyph]:
    """p_S as a ball, n_S as an arrow, the probe frame's axes and the pre-contact point."""
    p = np.asarray(point_m, float)
    n = np.asarray(normal, float)
    n = n / (np.linalg.norm(n) or 1.0)
    out = [Glyph("_p", pv.Sphere(radius=0.008, center=p), {"color": COLOURS["probe_point"]}),
           Glyph("_n", pv.Arrow(start=p, direction=n, scale=arrow_m), {"color": COLOURS["probe_normal"]})]
    if T_B_probe is not None:
        T = np.asarray(T_B_probe, float)
        ends = T[:3, 3] + 0.05 * T[:3, :3].T
        out += [Glyph(f"_a{i}", segments(T[:3, 3], ends[i]), {"color": c, "line_width": 4})
                for i, c in enumerate(AXIS_COLOURS)]
    if precontact_m is not None:
        out.append(Glyph("_pre", pv.Sphere(radius=0.006, center=np.asarray(precontact_m, float)),
                         {"color": COLOURS["precontact"]}))
    return out


def marker(point_m: np.ndarray) -> pv.PolyData:
    return pv.Sphere(radius=0.012, center=np.asarray(point_m, float))
