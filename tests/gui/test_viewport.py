"""The 3D view: coalesced frames drawn on the render thread, live points in place, teardown."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest


@pytest.fixture
def view(qtbot):
    from PySide6.QtWidgets import QMainWindow

    from echogui.gui.viewport import Viewport

    w = QMainWindow()
    v = Viewport(w)
    w.setCentralWidget(v)
    w.resize(800, 600)
    w.show()
    qtbot.waitExposed(w)
    yield v
    v.close_viewport()
    w.close()
    w.deleteLater()


def _blocks(n_blocks: int, per_block: int, seed: int = 0):
    """Blocks whose z is the block's index, so a displayed point tells which block it came from."""
    rng = np.random.default_rng(seed)
    out = []
    for b in range(n_blocks):
        xy = rng.uniform(-0.2, 0.2, (per_block, 2))
        out.append(np.c_[xy, np.full(per_block, float(b))])
    return out


def _shown(v) -> np.ndarray:
    from vtkmodules.util.numpy_support import vtk_to_numpy

    poly = v.plotter.actors["live"].GetMapper().GetInput()
    return vtk_to_numpy(poly.GetPoints().GetData()).astype(float)


def test_blocks_coalesce_into_few_frames_and_every_point_counts(view, qtbot):
    v = view
    v.render_immediately()
    before = v.render_count
    blocks = _blocks(50, 1500)  # 75,000 points, arriving faster than any frame
    for b in blocks:
        v.append_live_points(b)
    assert v.live_point_count == 75000
    qtbot.wait(500)
    frames = v.render_count - before
    assert 1 <= frames <= 7  # at most max_render_hz (12 Hz) over 0.5 s, not one per block
    qtbot.waitUntil(lambda: not v._frame_busy, timeout=3000)
    v.render_immediately()
    shown = _shown(v)
    assert len(shown) == v.max_display_points == 15000
    # every displayed point is a streamed one, and the sample covers the whole stream
    # (reservoir sampling: ~300 of each block's 1500, not just the first 10 blocks)
    per_block = np.bincount(shown[:, 2].astype(int), minlength=50)
    assert per_block.sum() == 15000
    assert per_block.min() > 150 and per_block.max() < 450
    every = {tuple(p) for p in np.vstack(blocks).astype(np.float32)}  # VTK keeps float32
    assert all(tuple(p) in every for p in shown.astype(np.float32)[::37])


def test_live_points_are_updated_in_place(view, qtbot):
    v = view
    blocks = _blocks(12, 1500, seed=1)  # more than the display holds: the buffer is full
    for b in blocks:
        v.append_live_points(b)
    v.render_immediately()
    actor = v.plotter.actors["live"]
    poly = actor.GetMapper().GetInput()
    first = _shown(v).copy()
    v.append_live_points(_blocks(1, 30000, seed=2)[0] + [0.0, 0.0, 100.0])
    v.render_immediately()
    # the same actor and the same data object: no new actor or mesh per block
    assert v.plotter.actors["live"] is actor
    assert actor.GetMapper().GetInput() is poly
    now = _shown(v)
    assert len(now) == len(first) == v.max_display_points
    assert (now[:, 2] >= 100.0).sum() > 0.3 * len(now)  # 30k of 48k points seen are new ones
    assert v.live_point_count == 12 * 1500 + 30000


def test_clear_live_points_starts_over(view, qtbot):
    v = view
    v.append_live_points(_blocks(1, 500)[0])
    v.render_immediately()
    assert v.has_layer("live")
    v.clear_live_points()
    assert not v.has_layer("live") and v.live_point_count == 0
    v.append_live_points(_blocks(1, 200)[0])
    v.render_immediately()
    assert len(_shown(v)) == 200


def _record_frame_threads(v) -> list:
    """The thread of every frame the view draws from now on."""
    seen = []
    draw = v._draw_frame

    def spy():
        seen.append(threading.get_ident())
        draw()

    v._draw_frame = spy
    return seen


def test_frames_are_drawn_on_the_render_thread(view, qtbot):
    v = view
    seen = _record_frame_threads(v)
    v.append_live_points(_blocks(1, 1000)[0])
    qtbot.waitUntil(lambda: len(seen) >= 1, timeout=3000)
    assert threading.main_thread().ident not in seen


def test_a_slow_frame_does_not_block_the_gui_thread(view, qtbot):
    """While a frame is being drawn (here made to take 0.5 s), the sensor-rate updates return
    at once: the GUI thread (STOP included) never waits for the frame on that path."""
    v = view
    draw = v._draw_frame

    def slow():
        with v.plotter.lock:
            time.sleep(0.5)
            draw()

    v._draw_frame = slow
    v.append_live_points(_blocks(1, 1000)[0])
    qtbot.waitUntil(lambda: v._frame_busy, timeout=3000)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.2, 0.3]
    v.show_tcp(np.eye(4))  # builds the TCP actors (a rare change: may wait for the frame)
    qtbot.waitUntil(lambda: not v._frame_busy, timeout=3000)
    qtbot.waitUntil(lambda: v._frame_busy, timeout=3000)  # the next (slow) frame
    from PySide6.QtCore import QPointF, QEvent, Qt
    from PySide6.QtGui import QMouseEvent

    widget = v.plotter.interactor
    t0 = time.perf_counter()
    for i, b in enumerate(_blocks(5, 1500, seed=3)):
        v.append_live_points(b)
        v.show_tcp(T)
        # the pointer passing over the view (no button held): dropped, not kept waiting
        p = QPointF(50.0 + i, 50.0)
        widget.mouseMoveEvent(QMouseEvent(QEvent.MouseMove, p, widget.mapToGlobal(p), Qt.NoButton, Qt.NoButton,
                                          Qt.NoModifier))
    elapsed = time.perf_counter() - t0
    assert v._frame_busy  # the frame was still being drawn all along
    assert elapsed < 0.1
    v._draw_frame = draw
    qtbot.waitUntil(lambda: not v._frame_busy, timeout=3000)
    v.render_immediately()  # the pose kept for the next frame is applied
    m = v.plotter.actors["tcp_0"].GetUserMatrix()
    assert [m.GetElement(i, 3) for i in range(3)] == pytest.approx([0.1, 0.2, 0.3])


def test_the_view_shows_the_scene(view, qtbot):
    v = view
    g = np.linspace(-0.1, 0.1, 60)
    x, y = np.meshgrid(g, g)
    v.set_points("raw", np.c_[x.ravel(), y.ravel(), np.zeros(x.size)], point_size=4)
    v.show_probe_pose([0, 0, 0], [0, 0, 1], T_B_probe=np.eye(4))
    v.plotter.view_xy()
    img = v.grab_image()
    assert img is not None and img.width() > 100
    from PySide6.QtGui import QColor

    pixels = [QColor(img.pixel(i, j)) for i in range(0, img.width(), 3) for j in range(0, img.height(), 3)]
    assert all(c.alpha() == 255 for c in pixels)  # opaque: it is painted over window grabs
    colours = {c.name() for c in pixels}
    assert "#ffffff" in colours  # the background
    assert "#5c7cfa" in colours  # the raw cloud's colour, drawn unlit
    assert "#e03131" in colours  # p_S and its normal


def test_close_stops_the_render_thread(qtbot):
    from echogui.gui.viewport import Viewport

    v = Viewport()
    v.show()
    qtbot.waitExposed(v)
    v.append_live_points(_blocks(1, 100)[0])
    qtbot.wait(200)
    v.close_viewport()
    assert not v._thread.isRunning()
    assert v.plotter._closed
    v.close_viewport()  # twice is fine
    v.request_render()  # and a late update does nothing
    v.append_live_points(_blocks(1, 100)[0])
    v.close()
    v.deleteLater()


def test_a_drag_turns_the_camera_and_asks_for_a_frame(view, qtbot):
    """The interactor never renders on the GUI thread: a drag changes the camera (under the
    scene lock) and the frame comes from the render thread."""
    from PySide6.QtCore import QEvent, QPointF, Qt
    from PySide6.QtGui import QMouseEvent

    v = view
    v.set_points("raw", _blocks(1, 2000)[0] * [1.0, 1.0, 0.01])
    v.reset_camera()
    v.render_immediately()
    widget = v.plotter.interactor
    before_pos = tuple(v.plotter.camera.position)
    before = v.render_count

    def ev(kind, x, buttons):
        p = QPointF(x, 200.0)
        button = Qt.LeftButton if kind != QEvent.MouseMove else Qt.NoButton
        return QMouseEvent(kind, p, widget.mapToGlobal(p), button, buttons, Qt.NoModifier)

    widget.mousePressEvent(ev(QEvent.MouseButtonPress, 200.0, Qt.LeftButton))
    for x in range(205, 300, 5):
        widget.mouseMoveEvent(ev(QEvent.MouseMove, float(x), Qt.LeftButton))
    widget.mouseReleaseEvent(ev(QEvent.MouseButtonRelease, 300.0, Qt.NoButton))
    assert tuple(v.plotter.camera.position) != pytest.approx(before_pos)
    qtbot.waitUntil(lambda: v.render_count > before and not v._frame_busy, timeout=3000)
    assert v.render_count - before <= 3  # 20 mouse events, a few frames


def test_frames_on_the_gui_thread_when_the_render_thread_is_off(qtbot, monkeypatch):
    """ECHOGUI_VIEWPORT_THREAD=0 (for a GPU driver that will not share a context between
    threads): the same throttled frames, drawn on the GUI thread, with every point counted."""
    from echogui.gui.viewport import Viewport

    monkeypatch.setenv("ECHOGUI_VIEWPORT_THREAD", "0")
    v = Viewport()
    v.resize(400, 300)
    v.show()
    qtbot.waitExposed(v)
    assert v._thread is None
    seen = _record_frame_threads(v)
    for b in _blocks(10, 500):
        v.append_live_points(b)
    qtbot.waitUntil(lambda: len(seen) >= 1 and not v._frame_busy, timeout=3000)
    assert set(seen) == {threading.main_thread().ident}
    assert v.live_point_count == 5000
    assert len(_shown(v)) == 5000
    v.close_viewport()
    v.close()
    v.deleteLater()


def test_the_robot_is_moved_by_its_actors_transforms_not_rebuilt(view, qtbot):
    from echogui.core import kinematics as kin

    v = view
    v.show_robot(kin.HOME_Q)
    v.render_immediately()
    names = [n for n in v.plotter.actors if n.startswith("robot_")]
    assert len(names) == 8
    actors = {n: v.plotter.actors[n] for n in names}
    data = {n: a.GetMapper().GetInput() for n, a in actors.items()}
    updates = v.robot_updates
    q = kin.HOME_Q + [0.3, -0.2, 0.1, 0.0, 0.4, 0.0]
    v.show_robot(q)
    v.show_robot(q)  # the same state again: nothing to do
    v.render_immediately()
    assert v.robot_updates == updates + 1
    F = kin.joint_frames(q)
    for n, a in actors.items():
        assert v.plotter.actors[n] is a and a.GetMapper().GetInput() is data[n]  # same actors, same meshes
        k = min(int(n.split("_")[1]), 6)
        M = np.array([[a.GetUserMatrix().GetElement(r, c) for c in range(4)] for r in range(4)])
        assert np.allclose(M, F[k])
    img = v.grab_image()
    assert img is not None
    v.clear_layer("robot")
    assert not any(n.startswith("robot_") for n in v.plotter.actors)


def test_a_plan_is_drawn_green_or_red(view, qtbot):
    from echogui.core import kinematics as kin
    from echogui.core.trajectory import JointPath

    v = view
    Q = JointPath(kin.HOME_Q, kin.HOME_Q + 0.3).qs(np.linspace(0, 1, 20))
    v.show_motion_plan([(Q, True)])
    assert "plan_ok_sweep" in v.plotter.actors and "plan_bad_sweep" not in v.plotter.actors
    v.show_motion_plan([(Q, False)])
    assert "plan_bad_lines" in v.plotter.actors and "plan_ok_lines" not in v.plotter.actors
    v.render_immediately()
