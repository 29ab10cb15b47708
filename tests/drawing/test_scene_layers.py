"""The 3D view's scene without a widget (drawing.scene.Scene on an off-screen pyvista plotter, no
frame rendered): layers, what is kept for the next frame, what costs nothing when unchanged."""

import numpy as np
import pytest
import pyvista as pv

from echogui.core import kinematics as kin
from echogui.core.geometry import make_T
from echogui.drawing.scene import LiveCloud, Scene, vtk_matrix


class CountingScene(Scene):
    def __init__(self, plotter, **kw):
        super().__init__(plotter, **kw)
        self.requests = 0
        self.picked = []

    def request_render(self) -> None:
        self.requests += 1

    def on_picked(self, point) -> None:
        self.picked.append(point)


@pytest.fixture
def scene():
    plotter = pv.Plotter(off_screen=True)
    yield CountingScene(plotter, max_display_points=500)
    plotter.close()


def _user_matrix(scene, name):
    m = scene.plotter.actors[name].GetUserMatrix()
    return np.array([[m.GetElement(r, c) for c in range(4)] for r in range(4)])


def test_layers_are_added_hidden_and_cleared(scene):
    scene.set_points("raw", np.random.default_rng(0).normal(size=(2000, 3)), pickable=True)
    assert scene.layers() == ["raw"] and scene.is_visible("raw")
    assert len(scene._pick_points) == 500  # the display keeps a sample; the pick layer is it
    scene.set_visible("raw", False)
    assert not scene.plotter.actors["raw"].GetVisibility()
    scene.clear_layer("raw")
    assert not scene.has_layer("raw") and "raw" not in scene.plotter.actors
    scene.set_points("raw", np.zeros((0, 3)))  # nothing to show: no layer
    assert not scene.has_layer("raw")


def test_the_tcp_and_the_fan_move_at_the_next_frame_and_an_unchanged_pose_costs_nothing(scene):
    T = make_T(np.eye(3), [0.1, 0.2, 0.3])
    T_C_L = make_T(np.eye(3), [0.0, 0.075, -0.12])
    scene.show_tcp(T, T_C_L)
    assert scene.has_layer("tcp") and scene.has_layer("scan_plane")
    assert set(scene._pending_place) == {"tcp", "scan_plane"}  # kept, not yet in VTK
    scene._apply_pending()
    assert not scene._pending_place
    np.testing.assert_allclose(_user_matrix(scene, "scan_plane"), T @ T_C_L)
    n = scene.requests
    scene.show_tcp(T.copy(), T_C_L.copy())
    assert scene.requests == n and not scene._pending_place
    scene.show_tcp(T, None)  # no extrinsics: no fan
    assert not scene.has_layer("scan_plane")


def test_the_robot_is_built_once_and_then_only_moved(scene):
    q = np.array(kin.HOME_Q, float)
    scene.show_robot(q)
    parts = [n for n in scene.plotter.actors if n.startswith("robot_")]
    assert parts and len(scene._pending_actor_place) == len(parts)
    scene._apply_pending()
    assert scene.robot_updates == 1
    scene.show_robot(q.copy())  # unchanged: nothing kept
    assert not scene._pending_actor_place
    scene.show_robot(q + 0.1)
    assert [n for n in scene.plotter.actors if n.startswith("robot_")] == parts
    scene.show_robot(np.full(6, np.nan))  # not a pose: ignored
    scene.clear_layer("robot")
    assert scene._robot_q is None and not any(n.startswith("robot_") for n in scene.plotter.actors)


def test_live_points_reach_vtk_at_the_next_frame_in_one_buffer(scene):
    scene.append_live_points(np.ones((300, 3)))
    assert not scene.has_layer("live") and scene.live_point_count == 300
    scene._apply_pending()
    buf = scene._live_cloud.buf
    scene.append_live_points(2 * np.ones((900, 3)))
    scene._apply_pending()
    assert scene._live_cloud.buf is buf and scene._live_cloud.n == 500 == scene.plotter.actors["live"].GetMapper()\
        .GetInput().GetNumberOfPoints()
    scene.clear_live_points()
    assert scene.live_point_count == 0 and not scene.has_layer("live")


def test_live_cloud_rebuilds_its_cells_only_while_it_fills():
    cloud = LiveCloud(4)
    cloud.update(np.zeros((2, 3)))
    cells = cloud.poly.GetVerts()
    cloud.update(np.ones((2, 3)))
    assert cloud.poly.GetVerts() is cells and np.allclose(cloud.buf[:2], 1.0)
    cloud.update(np.ones((9, 3)))
    assert cloud.n == 4 and cloud.poly.GetNumberOfPoints() == 4


def test_focus_looks_at_the_points_from_the_given_direction(scene):
    pts = np.array([[0.0, 0.0, 0.0], [0.2, 0.2, 0.2]])
    scene.focus_on(pts, radius_m=0.5, direction=(0.0, 0.0, 1.0))
    cam = scene.plotter.camera
    np.testing.assert_allclose(cam.focal_point, np.percentile(pts, [2, 98], axis=0).mean(axis=0))
    np.testing.assert_allclose(np.subtract(cam.position, cam.focal_point), [0.0, 0.0, 1.6])


def test_vtk_matrix_is_the_pose():
    T = make_T(np.eye(3)[[1, 2, 0]], [1.0, 2.0, 3.0])
    m = vtk_matrix(T)
    assert [[m.GetElement(r, c) for c in range(4)] for r in range(4)] == T.tolist()
