"""The embedded 3D view, in the robot base frame {B}, metres.

Scene layers by name: bed, safety plane, TCP frame + LiDAR scan plane, sweep paths, live
points, calibration lines, and the Estimate stages (raw, preprocessed, aligned template,
p_S + normal + probe frame). Each layer can be shown/hidden. The layers' meshes are built
without Qt (`echogui.drawing`); this widget puts them on screen through VTK's native Qt
widget (`gui.vtk_view`, which says why not pyvistaqt's).

Frames are drawn on a render thread, because under Xvfb/llvmpipe one frame takes 20-160 ms
and the GUI thread (STOP included) must not wait for it. Every update only marks the view
dirty; a single-shot timer hands a frame to the thread at most `max_render_hz` times a
second. The scene lock is held by frames, by Qt events given to VTK and by every call that
changes the scene, so a rare change (a new layer, the camera) may wait for the frame being
drawn; the sensor-rate changes (live points, the TCP pose) do not touch VTK when they arrive
but are written into it at the hand-off, while the thread is idle. Live points are a uniform
sample of the stream for display only, written in place into a preallocated buffer.

`ECHOGUI_VIEWPORT_THREAD=0` draws the frames on the GUI thread instead (same throttle): only
Mesa (llvmpipe, under Xvfb) is tested with the render thread, and a GPU driver that does not
let an OpenGL context move between threads must not cost the operator the 3D view
(benchmarks/gui_latency.py with it off: main-thread p99 48 ms at load 2.5, against 8-10 ms).
"""

from __future__ import annotations

import functools
import os
import time

import numpy as np
import pyvista as pv
from PySide6.QtCore import QTimer, Signal, Slot
from PySide6.QtWidgets import QVBoxLayout, QWidget

from echogui.core.geometry import SECTOR_DEG
from echogui.drawing import meshes
from echogui.drawing.meshes import COLOURS, Glyph
from echogui.drawing.points import StreamSample, decimate
from echogui.gui.vtk_view import LiveCloud, RenderThread, ViewPlotter


def _scene(fn):
    """A Viewport method that touches VTK: it holds the scene lock (waits for a frame being
    drawn on the render thread, if any)."""

    @functools.wraps(fn)
    def locked(self, *args, **kwargs):
        with self.plotter.lock:
            return fn(self, *args, **kwargs)

    return locked


class Viewport(QWidget):
    """The 3D view. `point_picked(xyz)` is emitted for picks on the pickable cloud."""

    point_picked = Signal(object)

    def __init__(self, parent: QWidget | None = None, max_display_points: int = 15000,
                 max_render_hz: float = 10.0, render_thread: bool | None = None):
        super().__init__(parent)
        if render_thread is None:
            render_thread = os.environ.get("ECHOGUI_VIEWPORT_THREAD", "1").strip() not in ("0", "no", "off")
        # multi_samples=0: under llvmpipe MSAA alone doubles the cost of a frame (~50 -> ~100 ms
        # at 900x900), CPU time the GUI and device threads need too.
        # lighting="none" and unlit actors (see _add): per-fragment lighting is most of the cost
        # of a frame under llvmpipe, and points and a bed need no shading to be read.
        # Needs an X display (Xvfb): VTK draws into the widget's native X window.
        self.plotter = ViewPlotter(self, multi_samples=0, lighting="none")
        self.plotter.set_background("white")
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.plotter.interactor)
        self.max_display_points = int(max_display_points)
        self._render_timer = QTimer(self)
        self._render_timer.setObjectName("viewport-render-timer")
        self._render_timer.setSingleShot(True)
        self._min_interval_ms = int(1000 / max_render_hz)
        self._render_timer.setInterval(self._min_interval_ms)
        self._render_timer.timeout.connect(self._hand_off)
        self.last_render_s = 0.0
        self.render_count = 0
        self._dirty = False
        self._closed = False
        self._frame_busy = False  # a frame is being drawn on the render thread
        self._layers: dict[str, list[str]] = {}  # layer -> actor names
        self._visible: dict[str, bool] = {}
        # live points: the GUI thread's sample of the stream, copied into VTK's buffer at the next frame
        self._live = StreamSample(self.max_display_points)
        self._live_pending = False
        self._live_cloud: LiveCloud | None = None
        self._pending_place: dict[str, np.ndarray] = {}  # layer -> pose for the next frame
        self._tcp_last = None  # (T_B_C, T_C_L) last drawn by show_tcp
        self._fan_key = None
        self._pick_layer: str | None = None
        self._pick_points: np.ndarray | None = None
        self._press_pos = None
        self._picker = None
        self.plotter.add_axes()
        iren = self.plotter.iren
        if iren is not None:
            iren.add_observer("LeftButtonPressEvent", self._on_press)
            iren.add_observer("LeftButtonReleaseEvent", self._on_release)
        self._thread: RenderThread | None = None
        if render_thread:
            # looked up at every frame (tests wrap _draw_frame to see where frames are drawn)
            self._thread = RenderThread(lambda: self._draw_frame(), self._frame_finished)
            self._thread.frame_done.connect(self._on_frame_done)
            self._thread.start()
        self.plotter.interactor.changed = self.request_render

    # --- rendering ------------------------------------------------------------------
    # Every change marks the view dirty; a single-shot timer hands the frame to the render
    # thread at most max_render_hz times a second, and never sooner than twice the last
    # frame's duration after it (the frames, on the cores the LiDAR and robot threads need
    # too, take at most ~1/3 of the time). Changes that arrive at sensor rate (live points,
    # the TCP pose) are not written into VTK when they arrive but at the hand-off, when the
    # render thread is idle: the GUI thread never waits for a frame on that path.
    def request_render(self) -> None:
        self._dirty = True
        if self._closed or self._frame_busy or self._render_timer.isActive():
            return  # a frame being drawn: _on_frame_done schedules the next one
        self._render_timer.start()

    @Slot()
    def _hand_off(self) -> None:
        if self._closed or not self._dirty or self._frame_busy:
            return
        with self.plotter.lock:  # free: the render thread is idle
            self._apply_pending()
        self._dirty = False
        self._frame_busy = True
        self.render_count += 1
        if self._thread is None:  # ECHOGUI_VIEWPORT_THREAD=0: the frame on this thread
            try:
                self._draw_frame()
            finally:
                self._frame_busy = False
            self._on_frame_done()
            return
        self._thread.wake.set()

    def _draw_frame(self) -> None:
        """On the render thread."""
        t0 = time.perf_counter()
        self.plotter.render()
        self.last_render_s = time.perf_counter() - t0

    def _frame_finished(self) -> None:
        """On the render thread, before it says so (`frame_done`): a change may hand over again."""
        self._frame_busy = False

    @Slot()
    def _on_frame_done(self) -> None:
        if self._closed:
            return
        dur_ms = 1000.0 * self.last_render_s
        self._render_timer.setInterval(int(max(self._min_interval_ms - dur_ms, 2.0 * dur_ms, 1.0)))
        if self._dirty and not self._render_timer.isActive():
            self._render_timer.start()

    def render_immediately(self) -> None:
        """For screenshots and tests: draw a frame now, on this thread, bypassing the throttle
        (waits for a frame being drawn on the render thread)."""
        if self._closed:
            return
        self._render_timer.stop()
        with self.plotter.lock:
            self._apply_pending()
            self._dirty = False
            self.render_count += 1
            t0 = time.perf_counter()
            self.plotter.render()
            self.last_render_s = time.perf_counter() - t0

    def grab_image(self):
        """The view as a QImage (a native OpenGL window does not show in QWidget.grab())."""
        if self._closed:
            return None
        with self.plotter.lock:
            self._apply_pending()
            return self.plotter.grab_image()

    def _apply_pending(self) -> None:
        """Write the changes kept for the next frame into VTK (scene lock held)."""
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
        self.plotter.interactor.apply_resize()

    def close_viewport(self) -> None:
        """Stop the render thread and finalize the VTK render window (teardown; safe to call
        twice)."""
        if self._closed:
            return
        self._closed = True
        self._render_timer.stop()
        self.plotter.interactor.changed = None
        if self._thread is not None:
            self._thread.stopping = True
            self._thread.wake.set()
            self._thread.wait()
        self.plotter.close()

    def closeEvent(self, event) -> None:  # noqa: N802 - Qt name
        self.close_viewport()
        super().closeEvent(event)

    # --- layers ---------------------------------------------------------------------
    def layers(self) -> list[str]:
        return list(self._layers)

    def has_layer(self, layer: str) -> bool:
        return layer in self._layers

    def is_visible(self, layer: str) -> bool:
        return self._visible.get(layer, False)

    @_scene
    def set_visible(self, layer: str, visible: bool) -> None:
        self._visible[layer] = bool(visible)
        for name in self._layers.get(layer, []):
            actor = self.plotter.actors.get(name)
            if actor is not None:
                actor.SetVisibility(bool(visible))
        self.request_render()

    @_scene
    def clear_layer(self, layer: str) -> None:
        if layer == "live":  # the display only; the next block starts a new layer
            self._live_pending = False
            self._live_cloud = None
        self._pending_place.pop(layer, None)
        for name in self._layers.pop(layer, []):
            self.plotter.remove_actor(name, render=False)
        self.request_render()

    def _add_glyphs(self, layer: str, glyphs: list[Glyph]) -> None:
        for g in glyphs:
            self._add(layer, g.mesh, name_suffix=g.suffix, pickable=False, **g.style)

    @_scene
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

    @_scene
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

    @_scene
    def reset_camera(self) -> None:
        self.plotter.reset_camera(render=False)
        self.request_render()

    @_scene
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

    @_scene
    def view_isometric(self) -> None:
        self.plotter.view_isometric(render=False)
        self.plotter.reset_camera(render=False)
        self.request_render()

    # --- static scene ---------------------------------------------------------------
    @_scene
    def show_bed(self, vertices: np.ndarray | None = None, faces: np.ndarray | None = None,
                 bounds_m: tuple | None = None) -> None:
        # Opaque on purpose: a translucent actor adds a render pass to every frame (llvmpipe).
        self._add("bed", meshes.bed(vertices, faces, bounds_m), color=COLOURS["bed"], pickable=False)

    @_scene
    def show_mesh(self, layer: str, vertices: np.ndarray, faces: np.ndarray, color: str = "#cccccc",
                  opacity: float = 1.0) -> None:
        self._add(layer, meshes.triangle_mesh(vertices, faces), color=color, opacity=opacity, pickable=False)

    @_scene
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
        import vtkmodules.vtkCommonMath as cm

        m = cm.vtkMatrix4x4()
        for r in range(4):
            for c in range(4):
                m.SetElement(r, c, float(T[r, c]))
        for name in self._layers.get(layer, []):
            actor = self.plotter.actors.get(name)
            if actor is not None:
                actor.SetUserMatrix(m)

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
    @_scene
    def show_paths(self, paths: list[tuple[np.ndarray, np.ndarray, bool]]) -> None:
        """Planned sweep paths as (start_xyz, end_xyz, approved) — green if approved, red if not."""
        self.clear_layer("paths")
        self._add_glyphs("paths", meshes.sweep_paths(paths))

    @_scene
    def show_probe_pose(self, point_m: np.ndarray, normal: np.ndarray, T_B_probe: np.ndarray | None = None,
                        precontact_m: np.ndarray | None = None, arrow_m: float = 0.08) -> None:
        self.clear_layer("probe")
        self._add_glyphs("probe", meshes.probe_pose(point_m, normal, T_B_probe, precontact_m, arrow_m))

    @_scene
    def show_marker(self, point_m: np.ndarray | None) -> None:
        if point_m is None:
            self.clear_layer("marker")
            return
        self._add("marker", meshes.marker(point_m), color=COLOURS["marker"], pickable=False)

    # --- picking --------------------------------------------------------------------
    @_scene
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

    @_scene
    def world_to_display(self, point_m: np.ndarray) -> tuple[float, float]:
        """Display coordinates (VTK convention: origin bottom-left) of a point in {B}."""
        ren = self.plotter.renderer
        ren.SetWorldPoint(*np.asarray(point_m, float), 1.0)
        ren.WorldToDisplay()
        x, y, _ = ren.GetDisplayPoint()
        return float(x), float(y)

    @_scene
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
        self.point_picked.emit(point)
        return point

    def _event_position(self):
        # pyvista hands observers the interactor style; the position lives on the interactor
        return self.plotter.iren.interactor.GetEventPosition()

    def _on_press(self, _obj, _event) -> None:
        self._press_pos = self._event_position()

    def _on_release(self, _obj, _event) -> None:
        # A click (not a drag, which rotates the camera) picks.
        if self._press_pos is None or self._pick_layer is None:
            return
        x0, y0 = self._press_pos
        x1, y1 = self._event_position()
        self._press_pos = None
        if abs(x1 - x0) + abs(y1 - y0) <= 3:
            self.pick_at_display(x1, y1)
