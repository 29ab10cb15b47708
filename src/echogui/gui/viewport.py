"""The embedded 3D view, in the robot base frame {B}, metres.

The scene itself, its layers and what they show, has no Qt (`drawing.scene.Scene`); this
widget is that scene on VTK's native Qt widget (`gui.vtk_view`, which says why not
pyvistaqt's), with the frames' throttle, the render thread and the mouse's picks.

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

import os
import time

import numpy as np
from PySide6.QtCore import Qt, QTimer, Signal, Slot
from PySide6.QtWidgets import QVBoxLayout, QWidget

from echogui.drawing.scene import Scene
from echogui.gui.vtk_view import RenderThread, ViewPlotter


IDLE_PER_FRAME = 2.0  # the render thread's idle time after a frame, in frame durations


class Viewport(QWidget, Scene):
    """The 3D view: the scene (`drawing.scene.Scene`) on screen. `point_picked(xyz)` is emitted
    for picks on the pickable cloud."""

    point_picked = Signal(object)

    def __init__(self, parent: QWidget | None = None, max_display_points: int = 15000,
                 max_render_hz: float = 12.0, render_thread: bool | None = None):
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
        Scene.__init__(self, self.plotter, max_display_points)
        self._render_timer = QTimer(self)
        self._render_timer.setObjectName("viewport-render-timer")
        self._render_timer.setSingleShot(True)
        # precise: a coarse timer may fire 5 % late, which alone took the drawn arm below 10 Hz
        self._render_timer.setTimerType(Qt.TimerType.PreciseTimer)
        self._min_interval_s = 1.0 / max_render_hz
        self._last_hand_off = 0.0  # perf_counter of the last frame handed to the thread
        self._last_frame_end = 0.0  # and of its end (written on the render thread)
        self._render_timer.timeout.connect(self._hand_off)
        self.last_render_s = 0.0
        self.render_count = 0
        self._dirty = False
        self._frame_busy = False  # a frame is being drawn on the render thread
        self._press_pos = None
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
    # thread at most max_render_hz times a second (counted from the last hand-off, so the
    # signals' own latency does not lower the rate), and never sooner than twice the last
    # frame's duration after its end (the frames, on the cores the LiDAR and robot threads
    # need too, take at most ~1/3 of the time). Both waits are counted when the timer starts:
    # restarting the whole interval when a change came after the frame's end held the drawn
    # arm at 9.5 Hz with 30 ms frames (11 Hz now, benchmarks/robot_view.py). Changes that
    # arrive at sensor rate (live points, the TCP pose) are not written into VTK when they
    # arrive but at the hand-off, when the render thread is idle: the GUI thread never waits
    # for a frame on that path.
    def request_render(self) -> None:
        self._dirty = True
        if self._closed or self._frame_busy or self._render_timer.isActive():
            return  # a frame being drawn: _on_frame_done schedules the next one
        self._schedule()

    def _schedule(self) -> None:
        """Start the hand-off timer for what is left of both waits (the rate's, from the last
        hand-off, and the idle time's, from the last frame's end), computed now: a change that
        arrives after the frame is done must not wait the whole interval again."""
        now = time.perf_counter()
        wait_s = max(self._min_interval_s - (now - self._last_hand_off),
                     IDLE_PER_FRAME * self.last_render_s - (now - self._last_frame_end), 0.0)
        self._render_timer.start(int(1000.0 * wait_s))

    @Slot()
    def _hand_off(self) -> None:
        if self._closed or not self._dirty or self._frame_busy:
            return
        with self.plotter.lock:  # free: the render thread is idle
            self._apply_pending()
        self._dirty = False
        self._frame_busy = True
        self.render_count += 1
        self._last_hand_off = time.perf_counter()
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
        self._last_frame_end = time.perf_counter()
        self.last_render_s = self._last_frame_end - t0

    def _frame_finished(self) -> None:
        """On the render thread, before it says so (`frame_done`): a change may hand over again."""
        self._frame_busy = False

    @Slot()
    def _on_frame_done(self) -> None:
        if self._closed:
            return
        if self._dirty and not self._render_timer.isActive():
            self._schedule()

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
            t0 = self._last_hand_off = time.perf_counter()
            self.plotter.render()
            self._last_frame_end = time.perf_counter()
            self.last_render_s = self._last_frame_end - t0

    def grab_image(self):
        """The view as a QImage (a native OpenGL window does not show in QWidget.grab())."""
        if self._closed:
            return None
        with self.plotter.lock:
            self._apply_pending()
            return self.plotter.grab_image()

    def _apply_pending(self) -> None:
        Scene._apply_pending(self)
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

    # --- picking --------------------------------------------------------------------
    def on_picked(self, point: np.ndarray) -> None:
        self.point_picked.emit(point)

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
