"""The UR5e in the 3D view, from core's kinematics: the arm as simple solids, one rigid part per
DH frame, and a planned motion as the arm's swept envelope coloured by the gate's verdict.

The arm is drawn as seven parts, part k defined once in DH frame {k} (`core.kinematics.
joint_frames`): the housing of joint k+1 (a cylinder along z_k) and link k (a cylinder from
frame k-1's origin to frame k's, which is fixed in {k} whatever the joint angles). Part 6
carries the tool (flange, probe holder, probe, the LiDAR on its mount). A new joint state
moves the parts by their user matrices (`part_poses`): the meshes are built once, so an
update costs seven 4x4 matrices and no VTK data upload.

Geometry: UR5e housings and link radii rounded from the data sheet; the links run through the
DH origins (the shoulder and elbow offsets, 138 and 131 mm, fold into d4 there), which is
where an operator needs to see them: elbow and wrist positions are exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyvista as pv

from echogui.core import kinematics as kin
from echogui.core.geometry import invert_T, transform_points
from echogui.core.planning import NOMINAL_T_C_L
from echogui.drawing.meshes import COLOURS, Glyph

ARM_COLOUR = "#c5ccd4"  # UR's light grey
JOINT_COLOUR = "#4f6d8f"  # the blue-grey joint caps
TOOL_COLOUR = "#495057"
LIDAR_COLOUR = "#1c7ed6"
# Housing of joint k+1 at frame k: (radius, length) m; link k radius (k = 1..6).
HOUSINGS = ((0.062, 0.13), (0.062, 0.14), (0.055, 0.12), (0.045, 0.11), (0.045, 0.10), (0.045, 0.09))
LINK_RADII = (0.060, 0.052, 0.042, 0.040, 0.040, 0.035)
# Where a plan is looked at from (a view direction for `Viewport.focus_on`): the patient's right,
# above, toward the feet, so the arm and its swept envelope are seen beyond the chest rather than
# in front of it.
PLAN_VIEW = (-0.6, -0.7, 1.3)
N_PARTS = 7
STAND_M = 0.45  # the column under the base, drawn down past the bed top (0.20 m below {B})
_RES = 18  # facets per cylinder: round enough at bedside distance, ~40 triangles each


def _cylinder(a: np.ndarray, b: np.ndarray, radius: float) -> pv.PolyData | None:
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    h = float(np.linalg.norm(d))
    if h < 1e-6:
        return None
    return pv.Cylinder(center=0.5 * (a + b), direction=d / h, radius=radius, height=h, resolution=_RES,
                       capping=True).triangulate()


def _merge(parts: list[pv.PolyData | None]) -> pv.PolyData:
    parts = [p for p in parts if p is not None]
    out = parts[0].copy()
    for p in parts[1:]:
        out = out.merge(p)
    return out.clean()


@dataclass
class ArmPart:
    index: int  # the DH frame it is fixed in
    mesh: pv.PolyData  # in that frame
    colour: str


def arm_parts(tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M, T_C_L: np.ndarray = NOMINAL_T_C_L) -> list[ArmPart]:
    """The arm's parts, each in its own DH frame (built once; `part_poses` places them)."""
    F = kin.joint_frames(np.zeros(6))  # any q: link k is rigid in {k}
    parts: list[ArmPart] = []
    # {0}: the foot on the base plate and the stand it is mounted on (fixed)
    foot = pv.Cylinder(center=(0, 0, 0.02), direction=(0, 0, 1), radius=0.075, height=0.04,
                       resolution=_RES).triangulate()
    stand = _cylinder((0, 0, -STAND_M), (0, 0, 0), 0.09)
    r0, l0 = HOUSINGS[0]
    parts.append(ArmPart(0, _merge([foot, stand]), JOINT_COLOUR))
    for k in range(1, N_PARTS):
        prev_in_k = transform_points(invert_T(F[k]), F[k - 1][:3, 3][None])[0]
        meshes = [_cylinder(prev_in_k, np.zeros(3), LINK_RADII[k - 1])]
        colour = ARM_COLOUR
        if k < 6:
            r, length = HOUSINGS[k]
            meshes.append(_cylinder((0, 0, -0.5 * length), (0, 0, 0.5 * length), r))
        parts.append(ArmPart(k, _merge(meshes), colour))
    # joint 1's housing turns with nothing (it is frame 0's z): draw it on the foot's part
    parts[0].mesh = _merge([parts[0].mesh, _cylinder((0, 0, 0.04), (0, 0, 0.04 + l0), r0)])
    parts.append(ArmPart(6, tool_mesh(tcp_offset_m, T_C_L), TOOL_COLOUR))
    return parts


def tool_mesh(tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M, T_C_L: np.ndarray = NOMINAL_T_C_L) -> pv.PolyData:
    """Flange, probe holder and probe along flange z to the TCP, and the C1 on its mount, in the
    flange frame {6}."""
    T_F_C = kin.tcp_transform(tcp_offset_m)
    T_F_L = T_F_C @ np.asarray(T_C_L, float)
    flange = _cylinder((0, 0, 0), (0, 0, 0.012), 0.032)
    holder = _cylinder((0, 0, 0.012), (0, 0, 0.6 * tcp_offset_m), 0.028)
    probe = _cylinder((0, 0, 0.6 * tcp_offset_m), (0, 0, tcp_offset_m), 0.018)
    lidar = pv.Box(bounds=(-0.028, 0.028, -0.028, 0.028, -0.021, 0.021)).triangulate()
    lidar = lidar.transform(T_F_L, inplace=False)
    arm = _cylinder((0, 0, 0.5 * tcp_offset_m), T_F_L[:3, 3], 0.008)  # the bracket to the LiDAR
    return _merge([flange, holder, probe, lidar, arm])


def part_poses(q, tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M) -> np.ndarray:
    """The user matrix of each part of `arm_parts` for joint angles q: (8,4,4) (frames 0..6, then
    the tool in frame 6)."""
    F = kin.joint_frames(q)
    return np.concatenate([F, F[6:7]], axis=0)


# ----------------------------------------------------------------- planned motions
def skeleton(q, tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M) -> np.ndarray:
    """The arm as 8 points: the DH origins {0}..{6} and the TCP, (8,3) in {B}."""
    F = kin.joint_frames(q)
    tcp = F[6] @ kin.tcp_transform(tcp_offset_m)
    return np.vstack([F[:, :3, 3], tcp[:3, 3]])


def _resample(Q: np.ndarray, n: int) -> np.ndarray:
    Q = np.asarray(Q, float).reshape(-1, 6)
    if len(Q) <= n:
        return Q
    return Q[np.unique(np.linspace(0, len(Q) - 1, n).round().astype(int))]


def swept_envelope(motions, samples: int = 16, ghosts: int = 5,
                   tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M, surfaces: bool = True) -> list[Glyph]:
    """A plan as the space the arm sweeps: for each link (shoulder to TCP) the surface its
    centre line traces over the motion, the arm's outline at a few instants, and the paths of
    elbow, wrist and TCP; green where the gate approved the motion, red where it refused it.
    Opaque lines plus one translucent surface per verdict (one extra render pass, not one per
    motion). `motions`: (q_path (n,6), approved) pairs, or objects with those attributes
    (`workflow.preview.PlannedPath`). `surfaces=False` draws the lines only: a tour of many
    hops overlaps its translucent surfaces many times over, which software rendering pays for
    on every frame (the calibration tour: 54-88 ms a frame, the arm drawn at 4.9 Hz, against
    18 ms / 9.6 Hz without it; benchmarks/robot_view.py)."""
    pairs = [(np.asarray(m[0] if isinstance(m, tuple) else m.q_path, float).reshape(-1, 6),
              bool(m[1] if isinstance(m, tuple) else m.approved)) for m in motions]
    out: list[Glyph] = []
    for ok in (True, False):
        group = [q for q, a in pairs if a == ok and len(q)]
        if not group:
            continue
        colour = COLOURS["path_ok" if ok else "path_bad"]
        tag = "ok" if ok else "bad"
        pts, tris, lines = [], [], []
        n_pts = 0
        for q_path in group:
            Q = _resample(q_path, samples)
            S = np.stack([skeleton(q, tcp_offset_m) for q in Q])  # (n, 8, 3)
            n = len(S)
            pts.append(S.reshape(-1, 3))
            if n >= 2:
                for j in range(1, 7):  # the links from the shoulder (1) to the TCP (7)
                    for i in range(n - 1):
                        a, b = n_pts + 8 * i + j, n_pts + 8 * (i + 1) + j
                        tris.append((3, a, b, b + 1))
                        tris.append((3, a, b + 1, a + 1))
            for i in np.unique(np.linspace(0, n - 1, min(ghosts, n)).round().astype(int)):
                lines.append([8] + list(range(n_pts + 8 * i, n_pts + 8 * i + 8)))
            for j in (2, 4, 7):  # elbow, wrist, TCP
                lines.append([n] + [n_pts + 8 * i + j for i in range(n)])
            n_pts += 8 * n
        P = np.vstack(pts)
        if tris and surfaces:
            out.append(Glyph(f"_{tag}_sweep", pv.PolyData(P, faces=np.asarray(tris).ravel()),
                             {"color": colour, "opacity": 0.25}))
        out.append(Glyph(f"_{tag}_lines", pv.PolyData(P, lines=np.concatenate([np.asarray(x) for x in lines])),
                         {"color": colour, "line_width": 2}))
    return out


def plan_view(paths, *extra_points) -> tuple[np.ndarray, float]:
    """What to look at to see a whole plan (`PlannedPath`s) from `PLAN_VIEW`: the arm's joints
    where each motion starts and where it ends, and `extra_points` (e.g. the chest under the
    sweeps, the target); and the radius that keeps them all in view (at least 0.4 m)."""
    arm = [skeleton(q) for p in paths if len(p.q_path) for q in (p.q_path[0], p.q_path[-1])]
    show = np.vstack([*arm, *(np.asarray(e, float).reshape(-1, 3) for e in extra_points)])
    return show, max(0.4, 0.9 * float(np.ptp(show, axis=0).max()))
