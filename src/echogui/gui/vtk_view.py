"""VTK's native Qt widget under pyvista's plotting API, with the scene lock and the render thread
the 3D view (`gui.viewport.Viewport`) draws through.

The widget is VTK's own (`vtkmodules.qt.QVTKRenderWindowInteractor`, a native child window
that VTK draws into with its own OpenGL context), not pyvistaqt's `QtInteractor`. That one is
a QOpenGLWidget, which switches the whole top-level window to OpenGL composition: every label
or progress-bar repaint anywhere in the window then recomposed the full 1600x1000 window
(13 ms idle, 40+ ms under load with software GL), on the main thread. With the native child
window a label repaint costs < 1 ms and a frame costs only the VTK render itself
(benchmarks/gui_latency.py).

Frames are drawn on a render thread (`RenderThread`; VTK releases the GIL while it renders),
because under Xvfb/llvmpipe one frame takes 20-160 ms and the GUI thread (STOP included) must
not wait for it. The scene has one lock (`SceneLock`): frames, Qt events given to VTK and
every call that changes the scene hold it.
"""

from __future__ import annotations

import functools
import inspect
import logging
import os
import threading
from typing import Callable

import numpy as np
from pyvista.plotting.plotter import BasePlotter
from pyvista.plotting.render_window_interactor import RenderWindowInteractor
from PySide6.QtCore import QThread, Signal
from PySide6.QtWidgets import QWidget

log = logging.getLogger(__name__)


class SceneLock:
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
            # next frame (the view's next hand-off) instead of waiting for this one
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

    Frames may be drawn on another thread (the view's render thread), so the scene has a lock:
    every BasePlotter method, every Qt event handed to VTK and every frame hold it, and a frame
    releases the OpenGL context afterwards (a GLX context is current in one thread at a time)."""

    def __init__(self, parent: QWidget | None = None, multi_samples: int = 0, lighting: str = "none"):
        self._lock = SceneLock()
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
    def lock(self) -> SceneLock:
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


class RenderThread(QThread):
    """Draws the view's frames, so that a frame (20-100 ms with software OpenGL) never blocks
    the GUI thread: VTK releases the GIL while it renders. The GUI thread hands a frame over
    (`wake`) only while this thread is idle; `finished()` runs here after each frame, then
    `frame_done` tells the GUI thread."""

    frame_done = Signal()

    def __init__(self, draw: Callable[[], None], finished: Callable[[], None]):
        super().__init__()
        self.setObjectName("viewport-render")
        self._draw, self._finished = draw, finished
        self.wake = threading.Event()
        self.stopping = False

    def run(self) -> None:
        _yield_cpu_to_the_gui()
        while True:
            self.wake.wait()
            self.wake.clear()
            if self.stopping:
                return
            try:
                self._draw()
            except Exception:  # a frame must never end the thread (the view would freeze)
                log.exception("viewport frame failed")
            finally:
                self._finished()
                self.frame_done.emit()
