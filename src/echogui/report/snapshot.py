"""The report's 3D snapshot: an off-screen render of what the operator saw in the 3D view at
the end of the examination: bed, scan, preprocessed surface, p_S with its normal and probe
frame, the marker, and the arm at the pre-contact pose (from core kinematics).

Off-screen with pyvista: under an X display (the app, Xvfb) VTK's GLX window; without one
(the command line on a headless machine) VTK's EGL window, chosen up front so VTK does not
first try X and print a warning for it.
"""

from __future__ import annotations

import os

import numpy as np

from echogui.core import kinematics as kin
from echogui.core import phantoms
from echogui.core.geometry import transform_points
from echogui.core.planning import DEFAULT_LAYOUT
from echogui.drawing import meshes
from echogui.drawing import robot as robot_drawing
from echogui.drawing.meshes import COLOURS
from echogui.drawing.points import decimate


def _headless_gl() -> None:
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def render_snapshot(content, size_px: tuple[int, int] = (1400, 1000), layout=DEFAULT_LAYOUT) -> np.ndarray | None:
    """An RGB image (h, w, 3) uint8 of the session's scene, or None when there is nothing to
    show (no scan and no pose)."""
    if content.raw_points is None and content.pose is None:
        return None
    _headless_gl()
    import pyvista as pv

    p = pv.Plotter(off_screen=True, window_size=size_px, lighting="none")
    try:
        p.set_background("white")
        bed = phantoms.load_bed()
        p.add_mesh(meshes.triangle_mesh(transform_points(layout.T_B_bed, bed.vertices), bed.faces),
                   color=COLOURS["bed"], lighting=False)
        focus = []
        arm = None
        if content.raw_points is not None and len(content.raw_points):
            pts = decimate(content.raw_points, 40000)
            p.add_mesh(pv.PolyData(pts), color=COLOURS["raw"], point_size=2, render_points_as_spheres=False,
                       lighting=False)
            focus.append(pts)
        if content.clean_points is not None and len(content.clean_points):
            p.add_mesh(pv.PolyData(decimate(content.clean_points, 40000)), color=COLOURS["preprocessed"],
                       point_size=2, render_points_as_spheres=False, lighting=False)
        if content.marker_m is not None:
            p.add_mesh(meshes.marker(content.marker_m), color=COLOURS["marker"], lighting=False)
        pose = content.pose
        if pose is not None:
            T_pre = content.precontact_T
            for g in meshes.probe_pose(pose["probe_point_m"], pose["probe_normal"], pose.get("probe_pose"),
                                       None if T_pre is None else T_pre[:3, 3]):
                p.add_mesh(g.mesh, lighting=False, **g.style)
            focus.append(np.asarray(pose["probe_point_m"], float)[None])
            if T_pre is not None:
                q = kin.ik_nearest_home(T_pre, kin.tcp_transform())
                if q is not None:
                    for part, T in zip(robot_drawing.arm_parts(), robot_drawing.part_poses(q)):
                        a = p.add_mesh(part.mesh, color=part.colour, lighting=True)
                        a.user_matrix = T
                    p.add_light(pv.Light(light_type="headlight", intensity=0.9))
                    arm = robot_drawing.skeleton(q)
        # the scan's bulk (stray returns left out) and the whole arm
        P = np.vstack(focus) if focus else np.zeros((1, 3))
        lo, hi = np.percentile(P, 2, axis=0), np.percentile(P, 98, axis=0)
        if arm is not None:
            lo, hi = np.minimum(lo, arm.min(axis=0)), np.maximum(hi, arm.max(axis=0))
        centre = 0.5 * (lo + hi)
        r = max(0.3, 0.5 * float(np.linalg.norm(hi - lo)))
        d = np.array([0.8, -0.9, 1.0])
        d /= np.linalg.norm(d)
        p.camera.focal_point = tuple(centre)
        p.camera.position = tuple(centre + 2.4 * r * d)
        p.camera.up = (0.0, 0.0, 1.0)
        p.renderer.ResetCameraClippingRange()
        return np.asarray(p.screenshot(return_img=True))[..., :3].copy()
    finally:
        p.close()
