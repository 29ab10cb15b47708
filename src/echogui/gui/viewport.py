"""The embedded 3D view, in the robot base frame {B}, metres.

Scene layers by name: bed, safety plane, TCP frame + LiDAR scan plane, sweep paths, live
points, calibration lines, and the Estimate stages (raw, preprocessed, aligned template,
p_S + normal + probe frame). Each layer can be shown/hidden.

The view is VTK's own Qt widget (`vtkmodules.qt.QVTKRenderWindowInteractor`, a native child
window that VTK draws into with its own OpenGL context) under pyvista's plotting API
(`ViewPlotter`), not pyvistaqt's `QtInteractor`. That one is a QOpenGLWidget, which switches
the whole top-level window to OpenGL composition: every label or progress-bar repaint anywhere
in the window then recomposed the full 1600x1000 window (13 ms idle, 40+ ms under load with
software GL), on the main thread. With the native child window a label repaint costs < 1 ms
and a frame costs only the VTK render itself (benchmarks/gui_latency.py).

Frames are drawn on a render thread (`_RenderThread`; VTK releases the GIL while it renders),
because under Xvfb/llvmpipe one frame takes 20-160 ms and the GUI thread (STOP included) must
not wait for it. Every update only marks the view dirty; a single-shot timer hands a frame to
the thread at most `max_render_hz` times a second. The scene has one lock (`_SceneLock`):
frames, Qt events given to VTK and every call that changes the scene hold it, so a rare change
(a new layer, the camera) may wait for the frame being drawn; the sensor-rate changes (live
points, the TCP pose) do not touch VTK when they arrive but are written into it at the
hand-off, while the thread is idle. Live points are decimated for display only (reservoir
sampling) and written in place into a preallocated buffer.

`ECHOGUI_VIEWPORT_THREAD=0` draws the frames on the GUI thread instead (same throttle): only
Mesa (llvmpipe, under Xvfb) is tested with the render thread, and a GPU driver that does not
let an OpenGL context move between threads must not cost the operator the 3D view
(benchmarks/gui_latency.py with it off: main-thread p99 48 ms at load 2.5, against 8-10 ms).
"""

from __future__ import annotations

import functools
import inspect
import logging
import os
import threading
import time

import numpy as np
import pyvista as pv
from pyvista.plotting.plotter import BasePlotter
from pyvista.plotting.render_window_interactor import RenderWindowInteractor
from PySide6.QtCore import QThread, QTimer, Signal, Slot
from PySide6.QtWidgets import QVBoxLayout, QWidget

from echogui.core.geometry import SECTOR_DEG

log = logging.getLogger(__name__)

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
    "path_ok": "#2f9e44",
    "path_bad": "#e03131",
    "precontact": "#fab005",
}


def decimate(points: np.ndarray, max_points: int, seed: int = 0) -> np.ndarray:
    """A fixed-seed random subset (stable between frames, unlike striding a growing array)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    if len(points) <= max_points:
        return points
    idx = np.random.default_rng(seed).choice(len(points), size=max_points, replace=False)
    idx.sort()
    return points[idx]


def _segments(starts: np.ndarray, ends: np.ndarray) -> pv.PolyData:
    starts = np.asarray(starts, float).reshape(-1, 3)
    ends = np.asarray(ends, float).reshape(-1, 3)
    pts = np.empty((2 * len(starts), 3))
    pts[0::2], pts[1::2] = starts, ends
    return pv.line_segments_from_points(pts)


class _SceneLock:
    """A re-entrant lock for the VTK scene. Leaving its outermost level releases the OpenGL
    context if this thread made it current: a GLX context is current in one thread at a time,
    and VTK makes it current by itself (a frame, but also e.g. removing an actor, which frees
    its buffers), so whichever thread holds the scene next finds it free."""

    def __init__(self):
        self._lock = threading.RLock()
        self._local = threading.local()
        self.ren_win = None

    def acquire(self, blocking: bool = True) -> bool:
        if not self._lock.acquire(blocking):
            return False
        self._local.depth = getattr(self._local, "depth", 0) + 1
        return True

    def release(self) -> None:
        try:
            self._local.depth -= 1
            if self._local.depth == 0:
                rw = self.ren_win
                if rw is not None and rw.IsCurrent():
                    rw.ReleaseCurrent()
        finally:
            self._lock.release()

    def __enter__(self):
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _view_widget_class():
    """VTK's Qt widget on a plain QWidget base (a native window VTK renders into)."""
    import vtkmodules.qt

    vtkmodules.qt.QVTKRWIBase = "QWidget"  # the default; set in case anything changed it
    import vtkmodules.vtkRenderingOpenGL2  # noqa: F401 - the render window factory
    from vtkmodules.qt.QVTKRenderWindowInteractor import QVTKRenderWindowInteractor

    class ViewWidget(QVTKRenderWindowInteractor):
        """Every VTK call from a Qt event holds the scene lock; the interactor never renders
        itself (its EnableRender is off): an event that changes the view asks for a frame."""

        lock = None  # the plotter's scene lock, set by ViewPlotter
        changed = None  # callable: the view needs a new frame
        resize_pending = False

        def _getPixelRatio(self):  # noqa: N802 - VTK's name
            # VTK's version looks the screen up under the mouse cursor; the widget knows its own.
            return self.devicePixelRatioF()

        def _locked(self, handler, ev, changes: bool = True, wait: bool = True):
            # wait=False: an event VTK can do without (the pointer passing over the view) is
            # dropped rather than kept waiting for a frame being drawn
            if self.lock is None:  # not wired to a plotter yet
                return
            if not self.lock.acquire(blocking=wait):
                return
            try:
                handler(self, ev)
            finally:
                self.lock.release()
            if changes and self.changed is not None:
                self.changed()

        def paintEvent(self, ev):  # noqa: N802 - Qt names from here on
            # an expose (mapped, uncovered, resized): a new frame, from the render thread
            if self.changed is not None:
                self.changed()

        def resizeEvent(self, ev):
            # a resize (a banner appearing, the splitter moved) during a frame is applied at the
            # next frame (Viewport._apply_pending) instead of waiting for this one
            self.resize_pending = True
            self._locked(type(self).apply_resize, ev, wait=False)

        def apply_resize(self, _ev=None):
            if self.resize_pending:
                self.resize_pending = False
                QVTKRenderWindowInteractor.resizeEvent(self, None)  # uses the widget's size only

        def mousePressEvent(self, ev):
            self._locked(QVTKRenderWindowInteractor.mousePressEvent, ev)

        def mouseReleaseEvent(self, ev):
            self._locked(QVTKRenderWindowInteractor.mouseReleaseEvent, ev)

        def mouseMoveEvent(self, ev):
            # without a button held a move changes nothing (no frame needed, no need to wait)
            dragging = bool(ev.buttons())
            self._locked(QVTKRenderWindowInteractor.mouseMoveEvent, ev, changes=dragging, wait=dragging)

        def wheelEvent(self, ev):
            self._locked(QVTKRenderWindowInteractor.wheelEvent, ev)

        def keyPressEvent(self, ev):
            self._locked(QVTKRenderWindowInteractor.keyPressEvent, ev)

        def keyReleaseEvent(self, ev):
            self._locked(QVTKRenderWindowInteractor.keyReleaseEvent, ev, changes=False)

        def enterEvent(self, ev):
            self._locked(QVTKRenderWindowInteractor.enterEvent, ev, changes=False, wait=False)

        def leaveEvent(self, ev):
            self._locked(QVTKRenderWindowInteractor.leaveEvent, ev, changes=False, wait=False)

        def closeEvent(self, ev):  # finalizes the render window
            self._locked(QVTKRenderWindowInteractor.closeEvent, ev, changes=False)

    return ViewWidget


class ViewPlotter(BasePlotter):
    """pyvista's plotting API (add_mesh, actors, camera, view_xy, close...) on VTK's native Qt
    widget. `interactor` is the QWidget to put in a layout.

    Frames may be drawn on another thread (Viewport's render thread), so the scene has a lock:
    every BasePlotter method, every Qt event handed to VTK and every frame hold it, and a frame
    releases the OpenGL context afterwards (a GLX context is current in one thread at a time)."""

    def __init__(self, parent: QWidget | None = None, multi_samples: int = 0, lighting: str = "none"):
        self._lock = _SceneLock()
        self.interactor = _view_widget_class()(parent)
        self.interactor.lock = self._lock
        BasePlotter.__init__(self, lighting=lighting)
        self.ren_win = self.interactor.GetRenderWindow()
        self._lock.ren_win = self.ren_win
        self.ren_win.SetMultiSamples(int(multi_samples))
        for renderer in self.renderers:
            renderer.view_isometric()
            self.ren_win.AddRenderer(renderer)
        self.iren = RenderWindowInteractor(self, interactor=self.interactor._Iren)
        # pyvista observes every mouse move (for its own widgets); nothing here needs it
        self.iren.interactor.RemoveObservers("MouseMoveEvent")
        self.iren.initialize()
        self.enable_trackball_style()
        # The interactor style would render on every mouse move, on the GUI thread: frames are
        # asked for instead (ViewWidget.changed) and drawn where the owner decides.
        self.iren.interactor.EnableRenderOff()
        self.ren_win.ReleaseCurrent()
        self._first_time = False  # BasePlotter.render renders only after this

    @property
    def lock(self) -> _SceneLock:
        return self._lock

    def render(self) -> None:
        """Draw a frame now, on the calling thread (under the scene lock)."""
        with self._lock:
            if self._closed or self.ren_win is None:
                return
            BasePlotter.render(self)  # leaving the lock releases the context

    def grab_image(self):
        """The current frame as a QImage (for screenshots: QWidget.grab cannot see a native
        OpenGL window)."""
        from PySide6.QtGui import QImage
        from vtkmodules.util.numpy_support import vtk_to_numpy

        with self._lock:
            if self._closed or self.ren_win is None:
                return None
            BasePlotter.render(self)
            w, h = self.ren_win.GetSize()
            import vtkmodules.vtkCommonCore as cc

            arr = cc.vtkUnsignedCharArray()
            self.ren_win.GetRGBACharPixelData(0, 0, w - 1, h - 1, 1, arr)
        # RGB only (the background's alpha is 0); VTK's rows go bottom-up
        rgb = np.ascontiguousarray(vtk_to_numpy(arr).reshape(h, w, 4)[::-1, :, :3])
        return QImage(rgb.data, w, h, 3 * w, QImage.Format_RGB888).copy()

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            widget = self.interactor
            widget.changed = None
            ren_win = widget._RenderWindow
            iren = widget._Iren
            super().close()  # rendering off, renderers cleared, the render window finalized
            try:
                widget.Finalize()
            except RuntimeError:  # the Qt side is already gone
                pass
            # Break the reference cycles that run through VTK (the widget's bound methods are
            # observers of its own interactor; the render window holds pyvista's renderers):
            # Python's collector cannot see those, and they would keep all of it alive.
            iren.RemoveAllObservers()
            ren_win.RemoveAllObservers()
            renderers = ren_win.GetRenderers()
            renderers.InitTraversal()
            for _ in range(renderers.GetNumberOfItems()):
                r = renderers.GetNextItem()
                if r is not None:
                    ren_win.RemoveRenderer(r)


def _locked_method(fn):
    @functools.wraps(fn)
    def locked(self, *args, **kwargs):
        with self._lock:
            return fn(self, *args, **kwargs)

    return locked


# Every BasePlotter method of ViewPlotter holds the scene lock (tests and tools call the
# plotter directly, e.g. plotter.view_xy(), while a frame may be drawn on the render thread).
for _name in dir(BasePlotter):
    if _name.startswith("__") or _name in ViewPlotter.__dict__:
        continue
    _attr = inspect.getattr_static(BasePlotter, _name)
    if inspect.isfunction(_attr):
        setattr(ViewPlotter, _name, _locked_method(_attr))
del _name, _attr


def _yield_cpu_to_the_gui() -> None:
    """Run the frames' threads (the calling one and Mesa's llvmpipe rasterizers, when the GL is
    software) at nice +5, like the estimate's process: on busy cores the GUI thread and the
    device threads go first, a frame only comes later. Linux only (per-thread nice)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 5)
        for tid in os.listdir("/proc/self/task"):
            with open(f"/proc/self/task/{tid}/comm") as f:
                if f.read().startswith("llvmpipe"):
                    os.setpriority(os.PRIO_PROCESS, int(tid), 5)
    except (AttributeError, OSError):
        pass


class _RenderThread(QThread):
    """Draws the Viewport's frames, so that a frame (20-100 ms with software OpenGL) never
    blocks the GUI thread: VTK releases the GIL while it renders. The GUI thread hands a frame
    over only while this thread is idle (Viewport._hand_off) and hears back by `frame_done`."""

    frame_done = Signal()

    def __init__(self, view: "Viewport"):
        super().__init__()
        self.setObjectName("viewport-render")
        self._view = view
        self.wake = threading.Event()
        self.stopping = False

    def run(self) -> None:
        _yield_cpu_to_the_gui()
        view = self._view
        while True:
            self.wake.wait()
            self.wake.clear()
            if self.stopping:
                return
            try:
                view._draw_frame()
            except Exception:  # a frame must never end the thread (the view would freeze)
                log.exception("viewport frame failed")
            finally:
                view._frame_busy = False
                self.frame_done.emit()


class _LiveCloud:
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
        # live points: the GUI thread's reservoir, copied into VTK's buffer at the next frame
        self._live_res = np.empty((self.max_display_points, 3))
        self._live_n = 0  # points in the reservoir
        self._live_count = 0  # points seen
        self._live_rng = np.random.default_rng(0)
        self._live_pending = False
        self._live_cloud: _LiveCloud | None = None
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
        self._thread: _RenderThread | None = None
        if render_thread:
            self._thread = _RenderThread(self)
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
                self._live_cloud = _LiveCloud(self.max_display_points)
            self._live_cloud.update(self._live_res[:self._live_n])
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
        if vertices is not None and faces is not None:
            f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
            cells = np.hstack([np.full((len(f), 1), 3), f]).ravel()
            mesh = pv.PolyData(np.asarray(vertices, float), cells)
        else:
            b = bounds_m or (-0.45, 0.45, -1.0, 1.0, -0.18, 0.0)
            mesh = pv.Box(bounds=b)
        # Opaque on purpose: a translucent actor adds a render pass to every frame (llvmpipe).
        self._add("bed", mesh, color=COLOURS["bed"], pickable=False)

    @_scene
    def show_mesh(self, layer: str, vertices: np.ndarray, faces: np.ndarray, color: str = "#cccccc",
                  opacity: float = 1.0) -> None:
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        cells = np.hstack([np.full((len(f), 1), 3), f]).ravel()
        self._add(layer, pv.PolyData(np.asarray(vertices, float), cells), color=color, opacity=opacity,
                  pickable=False)

    @_scene
    def show_safety_plane(self, point_m: np.ndarray, normal: np.ndarray, size_m: float = 1.2) -> None:
        plane = pv.Plane(center=np.asarray(point_m, float), direction=np.asarray(normal, float),
                         i_size=size_m, j_size=size_m, i_resolution=8, j_resolution=8)
        # A grid of lines rather than a translucent sheet: it shows the plane without
        # hiding what is behind it, and stays in the opaque (cheap) render pass.
        self._add("safety_plane", plane.extract_all_edges(), color=COLOURS["safety_plane"], line_width=1.5,
                  pickable=False)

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
            axis_len = 0.06
            for i, c in enumerate(("#e03131", "#2f9e44", "#1c7ed6")):
                self._add("tcp", _segments(np.zeros(3), axis_len * np.eye(3)[i]), name_suffix=f"_{i}", color=c,
                          line_width=3, pickable=False)
        self._place("tcp", T_B_C)
        if T_C_L is None:
            if self.has_layer("scan_plane"):
                self.clear_layer("scan_plane")
            return
        if not self.has_layer("scan_plane") or self._fan_key != (tuple(sector_deg), range_m):
            self.clear_layer("scan_plane")
            th = np.deg2rad(np.linspace(sector_deg[0], sector_deg[1], 24))
            fan_L = np.c_[range_m * np.cos(th), range_m * np.sin(th), np.zeros_like(th)]
            pts_L = np.vstack([[0, 0, 0], fan_L])
            n = len(th)
            tris = np.hstack([np.full((n - 1, 1), 3), np.zeros((n - 1, 1), int),
                              np.arange(1, n)[:, None], np.arange(2, n + 1)[:, None]]).ravel()
            self._add("scan_plane", pv.PolyData(pts_L, tris).extract_all_edges(), color=COLOURS["scan_plane"],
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
        self._live_n = 0
        self._live_count = 0
        self._live_rng = np.random.default_rng(0)
        self.clear_layer("live")

    def append_live_points(self, points: np.ndarray) -> None:
        """Add streamed points. The display keeps a uniform random sample of everything seen
        (reservoir sampling, in place in a preallocated buffer), so the cost of an update does
        not grow with the sweep; VTK gets the sample at the next frame (no VTK call here)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        if len(pts) == 0:
            return
        res, n, cap = self._live_res, self._live_n, len(self._live_res)
        k = min(cap - n, len(pts))
        if k > 0:
            res[n:n + k] = pts[:k]
            self._live_n = n = n + k
        rest, seen = pts[k:], self._live_count + k
        if len(rest):
            # point i of the rest (the (seen+i+1)-th overall) enters with probability cap/(seen+i+1)
            n_total = seen + np.arange(1, len(rest) + 1)
            slot = (self._live_rng.random(len(rest)) * n_total).astype(np.int64)
            take = slot < cap
            res[slot[take]] = rest[take]
        self._live_count += len(pts)
        self._live_pending = True
        self.request_render()

    @property
    def live_point_count(self) -> int:
        return self._live_count

    # --- calibration, paths, pose ----------------------------------------------------
    @_scene
    def show_segments(self, layer: str, starts: np.ndarray, ends: np.ndarray, color: str | None = None,
                      line_width: float = 3.0) -> None:
        starts = np.asarray(starts, float).reshape(-1, 3)
        if len(starts) == 0:
            self.clear_layer(layer)
            return
        self.clear_layer(layer)
        self._add(layer, _segments(starts, ends), color=color or COLOURS.get(layer, "#444444"),
                  line_width=line_width, pickable=False)

    @_scene
    def show_paths(self, paths: list[tuple[np.ndarray, np.ndarray, bool]]) -> None:
        """Planned sweep paths as (start_xyz, end_xyz, approved) — green if approved, red if not."""
        self.clear_layer("paths")
        for i, (a, b, ok) in enumerate(paths):
            self._add("paths", _segments(a, b), name_suffix=f"_{i}",
                      color=COLOURS["path_ok" if ok else "path_bad"], line_width=5, pickable=False)
            self._add("paths", pv.Sphere(radius=0.008, center=np.asarray(a, float)), name_suffix=f"_s{i}",
                      color=COLOURS["path_ok" if ok else "path_bad"], pickable=False)

    @_scene
    def show_probe_pose(self, point_m: np.ndarray, normal: np.ndarray, T_B_probe: np.ndarray | None = None,
                        precontact_m: np.ndarray | None = None, arrow_m: float = 0.08) -> None:
        self.clear_layer("probe")
        p = np.asarray(point_m, float)
        n = np.asarray(normal, float)
        n = n / (np.linalg.norm(n) or 1.0)
        self._add("probe", pv.Sphere(radius=0.008, center=p), name_suffix="_p", color=COLOURS["probe_point"],
                  pickable=False)
        self._add("probe", pv.Arrow(start=p, direction=n, scale=arrow_m), name_suffix="_n",
                  color=COLOURS["probe_normal"], pickable=False)
        if T_B_probe is not None:
            T = np.asarray(T_B_probe, float)
            ends = T[:3, 3] + 0.05 * T[:3, :3].T
            for i, c in enumerate(("#e03131", "#2f9e44", "#1c7ed6")):
                self._add("probe", _segments(T[:3, 3], ends[i]), name_suffix=f"_a{i}", color=c, line_width=4,
                          pickable=False)
        if precontact_m is not None:
            self._add("probe", pv.Sphere(radius=0.006, center=np.asarray(precontact_m, float)),
                      name_suffix="_pre", color=COLOURS["precontact"], pickable=False)

    @_scene
    def show_marker(self, point_m: np.ndarray | None) -> None:
        if point_m is None:
            self.clear_layer("marker")
            return
        self._add("marker", pv.Sphere(radius=0.012, center=np.asarray(point_m, float)), color=COLOURS["marker"],
                  pickable=False)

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
