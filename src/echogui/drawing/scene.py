"""The 3D view's scene, with no Qt: named layers of actors on a pyvista plotter, in the robot
base frame {B}, metres.

Layers by name: bed, safety plane, TCP frame + LiDAR scan plane, the robot, the motion plan,
sweep paths, live points, calibration lines, and the Estimate stages (raw, preprocessed,
aligned template, p_S + normal + probe frame). Each layer can be shown/hidden. Their meshes
come from `drawing.meshes` and `drawing.robot`. Changes that arrive at sensor rate (live
points, the TCP pose, the arm's joints) are kept and written into VTK by `_apply_pending`, at
the moment a frame is handed over; every change calls `request_render`, which here does
nothing: `gui.viewport.Viewport` (this scene on VTK's Qt widget) throttles the frames and
draws them on its render thread. Every method that touches VTK holds the scene lock (the
plotter's `lock` when it has one, so frames and Qt events wait for each other).
"""

from __future__ import annotations

import functools
import threading

import numpy as np
import pyvista as pv

from echogui.core.geometry import SECTOR_DEG
from echogui.drawing import meshes
from echogui.drawing import robot as robot_drawing
from echogui.drawing.meshes import COLOURS, Glyph
from echogui.drawing.points import StreamSample, decimate


def scene_locked(fn):
    """A Scene method that touches VTK: it holds the scene lock (waits for a frame being drawn
    on a render thread, if any)."""

    @functools.wraps(fn)
    def locked(self, *args, **kwargs):
        with self.scene_lock:
            return fn(self, *args, **kwargs)

    return locked


class Scene:
    """The layers on `plotter` (a pyvista plotter: the view's, or an off-screen one). A Qt
    widget that is a Scene as well (`gui.viewport.Viewport`) has this __init__ called once
    more, without arguments, by PySide's cooperative QWidget.__init__; it then calls it with
    its plotter."""

    def __init__(self, plotter=None, max_display_points: int = 15000):
        self.plotter = plotter
        self.scene_lock = getattr(plotter, "lock", None) or threading.RLock()
        self.max_display_points = int(max_display_points)
        self._closed = False
        self._layers: dict[str, list[str]] = {}  # layer -> actor names
        self._visible: dict[str, bool] = {}
        # live points: the caller's sample of the stream, copied into VTK's buffer at the next frame
        self._live = StreamSample(self.max_display_points)
        self._live_pending = False
        self._live_cloud: LiveCloud | None = None
        self._pending_place: dict[str, np.ndarray] = {}  # layer -> pose for the next frame
        self._pending_actor_place: dict[str, np.ndarray] = {}  # actor -> pose for the next frame
        self._robot_q = None  # joint angles last given to show_robot
        self.robot_updates = 0  # joint states written into the scene (benchmarks)
        self._tcp_last = None  # (T_B_C, T_C_L) last drawn by show_tcp
        self._fan_key = None
        self._pick_layer: str | None = None
        self._pick_points: np.ndarray | None = None
        self._picker = None
        self._headlight = None

    def request_render(self) -> None:
        """The scene changed (a view draws it when it likes; an off-screen caller renders itself)."""

    def on_picked(self, point: np.ndarray) -> None:
        """A point picked on the pickable layer (`pick_at_display`)."""

    def _apply_pending(self) -> None:
        """Write the changes kept for the next frame into VTK (scene lock held): the live points,
        the layers and parts moved since the last frame."""
        if self._live_pending:
            self._live_pending = False
            new = self._live_cloud is None or not self.has_layer("live")
            if new:
                self._live_cloud = LiveCloud(self.max_display_points)
            self._live_cloud.update(self._live.points)
            if new:
                self._add("live", self._live_cloud.poly, color=COLOURS["live"], point_size=2.0,
                          render_points_as_spheres=False, pickable=False)
                actor = self.plotter.actors.get("live")
                if actor is not None:  # the data VTK draws is the buffer updated in place
                    actor.GetMapper().SetInputData(self._live_cloud.poly)
        for layer, T in self._pending_place.items():
            self._set_user_matrix(layer, T)
        self._pending_place.clear()
        if self._pending_actor_place:
            self.robot_updates += 1
            for name, T in self._pending_actor_place.items():
                actor = self.plotter.actors.get(name)
                if actor is not None:
                    actor.SetUserMatrix(vtk_matrix(T))
            self._pending_actor_place.clear()

    # --- layers ---------------------------------------------------------------------
    def layers(self) -> list[str]:
        return list(self._layers)

    def has_layer(self, layer: str) -> bool:
        return layer in self._layers

    def is_visible(self, layer: str) -> bool:
        return self._visible.get(layer, False)

    @scene_locked
    def set_visible(self, layer: str, visible: bool) -> None:
        self._visible[layer] = bool(visible)
        for name in self._layers.get(layer, []):
            actor = self.plotter.actors.get(name)
            if actor is not None:
                actor.SetVisibility(bool(visible))
        self.request_render()

    @scene_locked
    def clear_layer(self, layer: str) -> None:
        if layer == "live":  # the display only; the next block starts a new layer
            self._live_pending = False
            self._live_cloud = None
        self._pending_place.pop(layer, None)
        if layer == "robot":
            self._robot_q = None
        for name in self._layers.pop(layer, []):
            self._pending_actor_place.pop(name, None)
            self.plotter.remove_actor(name, render=False)
        self.request_render()

    def _add_glyphs(self, layer: str, glyphs: list[Glyph]) -> None:
        for g in glyphs:
            self._add(layer, g.mesh, name_suffix=g.suffix, pickable=False, **g.style)

    @scene_locked
    def _add(self, layer: str, mesh, name_suffix: str = "", **kw) -> None:
        name = f"{layer}{name_suffix}"
        kw.setdefault("reset_camera", False)
        kw.setdefault("lighting", False)
        self.plotter.add_mesh(mesh, name=name, render=False, **kw)
        names = self._layers.setdefault(layer, [])
        if name not in names:
            names.append(name)
        visible = self._visible.setdefault(layer, True)
        actor = self.plotter.actors.get(name)
        if actor is not None:
            actor.SetVisibility(visible)
        self.request_render()

    @scene_locked
    def set_points(self, layer: str, points: np.ndarray, color: str | None = None,
                   point_size: float = 2.0, pickable: bool = False, decimate_display: bool = True) -> None:
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        if len(pts) == 0:
            self.clear_layer(layer)
            return
        shown = decimate(pts, self.max_display_points) if decimate_display else pts
        cloud = pv.PolyData(shown)
        names = self._layers.get(layer, [])
        actor = self.plotter.actors.get(names[0]) if len(names) == 1 else None
        if actor is not None and color is None:
            # Same layer again (live points at 10 Hz): swap the data under the existing actor,
            # which costs far less than building a new actor with add_mesh.
            actor.GetMapper().SetInputData(cloud)
            self.request_render()
        else:
            self.clear_layer(layer)
            self._add(layer, cloud, color=color or COLOURS.get(layer, "#444444"), point_size=point_size,
                      render_points_as_spheres=False, pickable=pickable)
        if pickable:
            self._pick_layer = layer
            self._pick_points = shown

    @scene_locked
    def reset_camera(self) -> None:
        self.plotter.reset_camera(render=False)
        self.request_render()

    @scene_locked
    def focus_on(self, points: np.ndarray, radius_m: float | None = None,
                 direction=(0.8, -0.9, 1.0)) -> None:
        """Look at these points from the patient's left, above and toward the feet (the robot's side)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        if len(pts) == 0:
            return
        lo, hi = np.percentile(pts, 2, axis=0), np.percentile(pts, 98, axis=0)
        centre = 0.5 * (lo + hi)
        r = radius_m if radius_m is not None else max(0.15, 0.5 * float(np.linalg.norm(hi - lo)))
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        cam = self.plotter.camera
        cam.focal_point = tuple(centre)
        cam.position = tuple(centre + 3.2 * r * d)
        cam.up = (0.0, 0.0, 1.0)
        self.plotter.renderer.ResetCameraClippingRange()
        self.request_render()

    @scene_locked
    def view_isometric(self) -> None:
        self.plotter.view_isometric(render=False)
        self.plotter.reset_camera(render=False)
        self.request_render()

    # --- static scene ---------------------------------------------------------------
    @scene_locked
    def show_bed(self, vertices: np.ndarray | None = None, faces: np.ndarray | None = None,
                 bounds_m: tuple | None = None) -> None:
        # Opaque on purpose: a translucent actor adds a render pass to every frame (llvmpipe).
        self._add("bed", meshes.bed(vertices, faces, bounds_m), color=COLOURS["bed"], pickable=False)

    @scene_locked
    def show_mesh(self, layer: str, vertices: np.ndarray, faces: np.ndarray, color: str = "#cccccc",
                  opacity: float = 1.0) -> None:
        self._add(layer, meshes.triangle_mesh(vertices, faces), color=color, opacity=opacity, pickable=False)

    @scene_locked
    def show_safety_plane(self, point_m: np.ndarray, normal: np.ndarray, size_m: float = 1.2) -> None:
        self._add("safety_plane", meshes.plane_grid(point_m, normal, size_m), color=COLOURS["safety_plane"],
                  line_width=1.5, pickable=False)

    def show_tcp(self, T_B_C: np.ndarray, T_C_L: np.ndarray | None = None,
                 sector_deg: tuple[float, float] = SECTOR_DEG, range_m: float = 0.5) -> None:
        """TCP axes and, when the extrinsics are known, the LiDAR's scan sector as a fan.

        Called at the status rate (5 Hz) for as long as the devices are connected: the actors
        are built once (in the TCP and LiDAR frames) and then only moved, by their user
        matrix; an unchanged pose costs nothing (no render is requested)."""
        T_B_C = np.asarray(T_B_C, float)
        T_C_L = None if T_C_L is None else np.asarray(T_C_L, float)
        last = self._tcp_last
        if (last is not None and np.array_equal(last[0], T_B_C) and
                ((last[1] is None and T_C_L is None) or
                 (last[1] is not None and T_C_L is not None and np.array_equal(last[1], T_C_L)))
                and self.has_layer("tcp") and (T_C_L is None or self.has_layer("scan_plane"))):
            return
        self._tcp_last = (T_B_C.copy(), None if T_C_L is None else T_C_L.copy())
        if not self.has_layer("tcp"):
            self._add_glyphs("tcp", meshes.frame_axes())
        self._place("tcp", T_B_C)
        if T_C_L is None:
            if self.has_layer("scan_plane"):
                self.clear_layer("scan_plane")
            return
        if not self.has_layer("scan_plane") or self._fan_key != (tuple(sector_deg), range_m):
            self.clear_layer("scan_plane")
            self._add("scan_plane", meshes.scan_fan(sector_deg, range_m), color=COLOURS["scan_plane"],
                      line_width=1.0, pickable=False)
            self._fan_key = (tuple(sector_deg), range_m)
        self._place("scan_plane", T_B_C @ T_C_L)

    def _place(self, layer: str, T: np.ndarray) -> None:
        """Move a layer's actors (defined in their own frame) to pose T in {B}, at the next frame
        (the TCP moves at the status rate: no waiting for a frame being drawn)."""
        self._pending_place[layer] = np.array(T, float)
        self.request_render()

    def _set_user_matrix(self, layer: str, T: np.ndarray) -> None:
        m = vtk_matrix(T)
        for name in self._layers.get(layer, []):
            actor = self.plotter.actors.get(name)
            if actor is not None:
                actor.SetUserMatrix(m)

    # --- the robot ---------------------------------------------------------------------
    def show_robot(self, q, tcp_offset_m: float | None = None) -> None:
        """The UR5e at joint angles q (rad). Called at the robot pose rate (20 Hz) while
        connected: the parts' meshes are built once (`drawing.robot.arm_parts`) and then only
        moved, by their user matrices, written at the next frame hand-off (no waiting for a frame
        being drawn, no VTK call here); an unchanged q costs nothing."""
        q = np.asarray(q, float).reshape(6)
        if self._closed or not np.all(np.isfinite(q)):
            return
        if self._robot_q is not None and np.array_equal(self._robot_q, q) and self.has_layer("robot"):
            return
        offset = robot_drawing.kin.DEFAULT_TCP_OFFSET_M if tcp_offset_m is None else float(tcp_offset_m)
        if not self.has_layer("robot"):
            self._build_robot(offset)
        self._robot_q = q.copy()
        poses = robot_drawing.part_poses(q, offset)
        for i, T in enumerate(poses):
            self._pending_actor_place[f"robot_{i}"] = T
        self.request_render()

    @scene_locked
    def _build_robot(self, tcp_offset_m: float) -> None:
        for i, part in enumerate(robot_drawing.arm_parts(tcp_offset_m)):
            # lit (a headlight): a solid without shading cannot be read as one
            self._add("robot", part.mesh, name_suffix=f"_{i}", color=part.colour, pickable=False, lighting=True,
                      smooth_shading=False)
        self._ensure_headlight()

    def _ensure_headlight(self) -> None:
        if getattr(self, "_headlight", None) is None:
            light = pv.Light(light_type="headlight", intensity=0.9)
            self.plotter.add_light(light)
            self._headlight = light

    @scene_locked
    def show_motion_plan(self, motions: list, reasons: tuple[str, ...] = (), surfaces: bool = True) -> None:
        """A plan before it moves: the arm's swept envelope, green where the gate approved a
        motion and red where it refused it (`drawing.robot.PlannedMotion`s); `surfaces=False`
        its lines only (a long tour: see `drawing.robot.swept_envelope`)."""
        self.clear_layer("plan")
        if motions:
            self._add_glyphs("plan", robot_drawing.swept_envelope(list(motions), surfaces=surfaces))

    # --- live points ------------------------------------------------------------------
    def clear_live_points(self) -> None:
        self._live.clear()
        self.clear_layer("live")

    def append_live_points(self, points: np.ndarray) -> None:
        """Add streamed points. The display keeps a uniform random sample of everything seen
        (reservoir sampling, in place in a preallocated buffer), so the cost of an update does
        not grow with the sweep; VTK gets the sample at the next frame (no VTK call here)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        if len(pts) == 0:
            return
        self._live.add(pts)
        self._live_pending = True
        self.request_render()

    @property
    def live_point_count(self) -> int:
        return self._live.seen

    # --- calibration, paths, pose ----------------------------------------------------
    @scene_locked
    def show_paths(self, paths: list[tuple[np.ndarray, np.ndarray, bool]]) -> None:
        """Planned sweep paths as (start_xyz, end_xyz, approved) — green if approved, red if not."""
        self.clear_layer("paths")
        self._add_glyphs("paths", meshes.sweep_paths(paths))

    @scene_locked
    def show_probe_pose(self, point_m: np.ndarray, normal: np.ndarray, T_B_probe: np.ndarray | None = None,
                        precontact_m: np.ndarray | None = None, arrow_m: float = 0.08) -> None:
        self.clear_layer("probe")
        self._add_glyphs("probe", meshes.probe_pose(point_m, normal, T_B_probe, precontact_m, arrow_m))

    @scene_locked
    def show_marker(self, point_m: np.ndarray | None) -> None:
        if point_m is None:
            self.clear_layer("marker")
            return
        self._add("marker", meshes.marker(point_m), color=COLOURS["marker"], pickable=False)

    # --- picking --------------------------------------------------------------------
    @scene_locked
    def set_pick_enabled(self, layer: str | None) -> None:
        """Clicks pick on this point layer (None: clicks only move the camera)."""
        self._pick_layer = layer
        self._pick_points = None
        if layer is not None:
            for name in self._layers.get(layer, []):
                actor = self.plotter.actors.get(name)
                if actor is not None:
                    pts = actor.GetMapper().GetInput().GetPoints()
                    from vtkmodules.util.numpy_support import vtk_to_numpy

                    self._pick_points = vtk_to_numpy(pts.GetData()).astype(float)

    @scene_locked
    def world_to_display(self, point_m: np.ndarray) -> tuple[float, float]:
        """Display coordinates (VTK convention: origin bottom-left) of a point in {B}."""
        ren = self.plotter.renderer
        ren.SetWorldPoint(*np.asarray(point_m, float), 1.0)
        ren.WorldToDisplay()
        x, y, _ = ren.GetDisplayPoint()
        return float(x), float(y)

    @scene_locked
    def pick_at_display(self, x: float, y: float) -> np.ndarray | None:
        """Pick the cloud point under display position (x, y); used by clicks and tests."""
        if self._pick_layer is None or self._closed:
            return None
        import vtkmodules.vtkRenderingCore as rc

        if self._picker is None:
            self._picker = rc.vtkPointPicker()
            self._picker.SetTolerance(0.01)
            self._picker.PickFromListOn()
        self._picker.InitializePickList()
        actors = [self.plotter.actors.get(n) for n in self._layers.get(self._pick_layer, [])]
        actors = [a for a in actors if a is not None and a.GetVisibility()]
        if not actors:
            return None
        for a in actors:
            self._picker.AddPickList(a)
        self._apply_pending()
        self.plotter.render()  # the picker reads the current camera; make sure it is up to date
        if not self._picker.Pick(float(x), float(y), 0.0, self.plotter.renderer):
            return None
        pid = self._picker.GetPointId()
        if pid < 0:
            return None
        data = self._picker.GetDataSet()
        point = np.array(data.GetPoint(pid), dtype=float)
        self.on_picked(point)
        return point


def vtk_matrix(T: np.ndarray):
    """A 4x4 pose as VTK's matrix (an actor's user matrix)."""
    import vtkmodules.vtkCommonMath as cm

    m = cm.vtkMatrix4x4()
    for r in range(4):
        for c in range(4):
            m.SetElement(r, c, float(T[r, c]))
    return m


class LiveCloud:
    """The live points' VTK data: one preallocated float32 buffer that VTK reads in place, and
    vertex cells for the first n points. An update copies the reservoir into the buffer; the
    cells are rebuilt only while the reservoir fills (its size changes)."""

    def __init__(self, capacity: int):
        import vtkmodules.vtkCommonCore as cc

        self.buf = np.zeros((max(1, int(capacity)), 3), np.float32)
        self.poly = pv.PolyData()
        self.n = -1
        self._pts = cc.vtkPoints()
        self._pts.SetDataTypeToFloat()
        self.poly.SetPoints(self._pts)

    def update(self, points: np.ndarray) -> None:
        import vtkmodules.vtkCommonCore as cc
        import vtkmodules.vtkCommonDataModel as dm
        from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

        n = min(len(points), len(self.buf))
        self.buf[:n] = points[:n]
        if n != self.n:
            self.n = n
            self._view = self.buf[:n]  # VTK reads this memory; keep the view alive
            arr = numpy_to_vtk(self._view, deep=False, array_type=cc.VTK_FLOAT)
            self._pts.SetData(arr)
            cells = dm.vtkCellArray()
            cells.SetData(numpy_to_vtkIdTypeArray(np.arange(n + 1, dtype=np.int64), deep=True),
                          numpy_to_vtkIdTypeArray(np.arange(n, dtype=np.int64), deep=True))
            self.poly.SetVerts(cells)
        else:
            self._pts.GetData().Modified()
            self._pts.Modified()
        self.poly.Modified()
