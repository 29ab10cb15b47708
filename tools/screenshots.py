"""Walk every step of the operator app and save PNGs to docs/screenshots/.

    python tools/screenshots.py [--out docs/screenshots] [--offline]
    python tools/screenshots.py --calibration-check [--out docs/screenshots/calibration-check]
    python tools/screenshots.py --clutter   # only 20-calibrate-clutter-set-aside, 21-estimate-denoised-surface
    python tools/screenshots.py --first-look  # the calibration tours drawn, the first look (docs/screenshots/first-look)

Re-runs itself under xvfb-run when there is no X display (the 3D view needs one).
Live mode (default): the real bedside flow on the simulated world — Connect, the fast
calibration, the two sweeps with live points, estimate, review and the move to the
pre-contact pose. Offline mode: a session made from the offline simulator's captures, opened
with File → Open. `--calibration-check`: the Calibrate page's fast calibration and its quick
check of the stored calibration (passed, then failed after the world's `mount` command moved
the LiDAR by 0.5 deg), and the sweeps planned at the bedside speed, into their own folder.
with File → Open. `--clutter` (issue 11's views, the other pictures left as they are): on an
offline session, a calibration with clutter in view (the board leaning on a side table, the
table top and the floor in the sector, taught poses) as the calibrate page reports it after a
run, and the estimate's denoised surface shown alone.
Settings go to a temporary folder, never the user's.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
def reexec_under_xvfb() -> None:
    if os.environ.get("DISPLAY") or os.environ.get("ECHOGUI_SCREENSHOTS_XVFB"):
        return
    if shutil.which("xvfb-run") is None:
        sys.exit("no X display and no xvfb-run: install xvfb")
    env = dict(os.environ, ECHOGUI_SCREENSHOTS_XVFB="1")
    env.pop("QT_QPA_PLATFORM", None)
    cmd = ["xvfb-run", "-a", "-s", "-screen 0 1920x1080x24 -noreset", sys.executable, *sys.argv]
    sys.exit(subprocess.call(cmd, env=env))


def app_settings(tmp: Path):
    """The Qt application and the app's settings for a run kept in `tmp` (QSettings in
    tmp/settings, sessions under tmp/sessions): the screenshot tools' and GUI benchmarks'."""
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    QSettings.setPath(QSettings.IniFormat, QSettings.UserScope, str(tmp / "settings"))
    app = QApplication.instance() or QApplication(sys.argv[:1])
    from echogui.gui.settings import load_settings

    settings = load_settings()
    settings.sessions_dir = str(tmp / "sessions")
    return app, settings


def show_window(settings, **kwargs):
    """The operator window on these settings, 1600 x 1000, shown."""
    from echogui.gui.main_window import MainWindow

    w = MainWindow(settings, **kwargs)
    w.resize(1600, 1000)
    w.show()
    return w


class Shooter:
    def __init__(self, app, window, out: Path):
        self.app, self.window, self.out = app, window, out
        self.n = 0
        self.saved: list[Path] = []

    def pump(self, seconds: float = 0.0) -> None:
        end = time.monotonic() + seconds
        while True:
            self.app.processEvents()
            if time.monotonic() >= end:
                return
            time.sleep(0.01)

    def connect(self, failed_shot: str | None = None) -> None:
        """Connect on the Connect page and wait for it; a failure photographed (`failed_shot`)
        and raised."""
        w = self.window
        c = w.controller
        w.pages["connect"].connect_button.click()
        self.wait(lambda: c.connected or "connect" in c.failures, 90, "connect")
        if not c.connected:
            if failed_shot:
                self.shot(failed_shot)
            raise RuntimeError(f"connect failed: {c.failures}")

    def wait(self, cond, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not cond():
            if time.monotonic() > end:
                raise TimeoutError(f"timed out waiting for {what}")
            self.pump(0.05)

    def shot(self, name: str, widget=None, screen: bool = False) -> None:
        """screen=True photographs the screen area of the window, dialogs on top included."""
        self.pump(0.3)
        if self.window.viewport is not None:
            self.window.viewport.render_immediately()
        self.pump(0.1)
        self.n += 1
        path = self.out / f"{self.n:02d}-{name}.png"
        if screen:
            g = self.window.frameGeometry()
            self.app.primaryScreen().grabWindow(0, g.x(), g.y(), g.width(), g.height()).save(str(path))
        else:
            target = widget or self.window
            pix = target.grab()
            self.paint_view(pix, target)
            pix.save(str(path))
        self.saved.append(path)
        print(f"saved {path.relative_to(REPO) if path.is_relative_to(REPO) else path}", flush=True)

    def paint_view(self, pix, target) -> None:
        """QWidget.grab() cannot see the 3D view (VTK draws into a native OpenGL window): paint
        the view's own frame over its place in the picture."""
        from PySide6.QtCore import QPoint, QRect
        from PySide6.QtGui import QPainter

        v = self.window.viewport
        if v is None or not v.isVisible():
            return
        view = v.plotter.interactor
        if not (target is view or target.isAncestorOf(view)):
            return
        img = v.grab_image()
        if img is None:
            return
        painter = QPainter(pix)
        painter.drawImage(QRect(view.mapTo(target, QPoint(0, 0)), view.size()), img)
        painter.end()


def offline_session(parent: Path, phantom: str = "standin"):
    """A session from the offline simulator: calibration capture, its calibration, sweeps (of
    `phantom`), raw cloud."""
    from echogui.core.calibration import CalibrationParams, calibrate
    from echogui.core.reconstruction import ReconstructionParams, reconstruct
    from echogui.core.session import Session
    from echogui.devices.sim.capture import SimOptions, simulate_calibration, simulate_sweeps

    s = Session.create(parent, name="screenshots")
    cal_capture, _cal_truth = simulate_calibration(SimOptions())
    s.save_calibration_capture(cal_capture)
    result = calibrate(cal_capture, CalibrationParams())
    s.save_calibration(result)
    T_C_L = np.asarray(result.T_C_L)
    sweeps, _truth = simulate_sweeps(SimOptions(phantom=phantom))
    s.save_sweep_capture(sweeps, complete=True)
    s.save_raw_cloud(reconstruct(sweeps, T_C_L, ReconstructionParams()))
    return s


def run_live(sh: Shooter, tmp: Path) -> None:
    """The bedside flow on the simulated world. Where a step cannot complete (the simulated
    robot refuses or stops), its error is photographed and the flow goes on from data the
    offline simulator makes, so every page still gets its picture."""
    w = sh.window
    c, wz = w.controller, w.wizard
    sh.shot("connect")
    sh.connect(failed_shot="connect-failed")
    sh.wait(lambda: w.status_area.last_snapshot is not None, 10, "status")
    sh.pump(1.0)
    sh.shot("connected")
    wz.next()
    cal = w.pages["calibrate"]
    cal.board_placed.setChecked(True)
    sh.shot("calibrate-ready")
    cal.run_button.click()
    sh.wait(lambda: cal.progress.value() >= 25 or not cal.busy, 400, "calibration progress")
    if cal.busy:
        sh.shot("calibrate-running")
    sh.wait(lambda: not cal.busy, 600, "calibration")
    if cal.pending is not None:
        sh.shot("calibrate-report")
        cal.accept_button.click()
    else:
        sh.shot("calibrate-failed", screen=True)
        for box in list(w.error_boxes):
            box.done(0)
        w.settings.last_calibration = str(offline_calibration(tmp))
        cal._refresh()
        cal.reuse_button.click()
        sh.shot("calibrate-reused-report")
    wz.next()
    sw = w.pages["sweeps"]
    sw.plan_button.click()
    sh.wait(lambda: sw.plan is not None or not sw.busy, 60, "sweep plan")
    sh.shot("sweeps-planned")
    moved = False
    if sw.start_button.isEnabled():
        sw.start_button.click()
        sh.wait(lambda: w.viewport.live_point_count > 8000 or not sw.busy, 300, "live points")
        if sw.busy:
            sh.shot("sweeps-live")
        sh.wait(lambda: not sw.busy, 600, "sweeps")
        moved = c.raw_cloud is not None
        sh.shot("sweeps-done" if moved else "sweeps-failed", screen=not moved)
    if not moved:
        for box in list(w.error_boxes):
            box.done(0)
        w.pages["connect"].start_disconnect()
        sh.wait(lambda: not w.pages["connect"].busy, 30, "disconnect")
        w.open_session(offline_session(tmp / "sessions").path)
        wz.go_to("sweeps")
        sh.shot("sweeps-offline-session")
    if wz.go_to("marker"):
        pick_marker(sh)
    estimate_and_review(sh, live=c.connected)
    if c.connected:
        lidar_unplugged_mid_sweep(sh)


def lidar_unplugged_mid_sweep(sh: Shooter) -> None:
    """A fault on the live world: the LiDAR's cable is pulled during the first sweep."""
    w = sh.window
    c, wz = w.controller, w.wizard
    for box in list(w.error_boxes):
        box.done(0)
    w.settings.sweep_speed_mm_s = 50.0
    # A fresh world (the robot back at its start pose; from the pre-contact pose the gate,
    # rightly, approves no path that passes the chest box) and the calibration just accepted.
    connect = w.pages["connect"]
    connect.start_disconnect()
    sh.wait(lambda: not c.connected and not connect.busy, 60, "disconnect")
    w.new_session()
    connect.start_connect()
    sh.wait(lambda: c.connected or "connect" in c.failures, 90, "reconnect")
    if not c.connected or not wz.go_to("calibrate"):
        return
    w.pages["calibrate"].reuse_last()
    if not wz.go_to("sweeps"):
        return
    sw = w.pages["sweeps"]
    sw.plan_button.click()
    sh.wait(lambda: not sw.busy, 60, "sweep plan")
    if not sw.start_button.isEnabled():
        return
    sw.start_button.click()
    start = w.viewport.live_point_count
    sh.wait(lambda: w.viewport.live_point_count > start + 3000 or not sw.busy, 300, "live points")
    c.devices.world.command("lidar unplug")
    sh.wait(lambda: not sw.busy, 120, "the sweeps to stop")
    sh.pump(1.0)
    sh.shot("sweeps-lidar-unplugged", screen=True)
    for box in list(w.error_boxes):
        box.done(0)


def offline_calibration(tmp: Path) -> Path:
    from echogui.core.calibration import CalibrationParams, calibrate, save_calibration
    from echogui.devices.sim.capture import SimOptions, simulate_calibration

    capture, _truth = simulate_calibration(SimOptions())
    path = tmp / "previous-session" / "calibration.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_calibration(path, calibrate(capture, CalibrationParams()))
    return path


def pick_marker(sh: Shooter) -> None:
    w = sh.window
    v = w.viewport
    pts = w.controller.raw_points
    # the marker: the highest point of the chest, clicked in a top view
    target = pts[np.argmax(pts[:, 2] - 10 * np.abs(pts[:, 0] + 0.45))] if pts is not None else None
    if target is None:
        return
    v.plotter.view_xy()
    v.focus_on(pts, direction=(0.0, -0.35, 1.0))
    v.render_immediately()
    v.pick_at_display(*v.world_to_display(target))
    sh.shot("marker-picked")


def run_offline(sh: Shooter, session_parent: Path) -> None:
    w = sh.window
    sh.shot("connect")
    s = offline_session(session_parent)
    w.open_session(s.path)
    sh.pump(0.5)
    wz = w.wizard
    if wz.go_to("calibrate"):
        sh.shot("calibrate-report")
    if wz.go_to("sweeps"):
        sh.shot("sweeps-done")
    if wz.go_to("marker"):
        pick_marker(sh)
    estimate_and_review(sh, live=False)


def run_clutter(sh: Shooter, tmp: Path) -> None:
    """The calibrate page after a calibration with clutter in view (the board's lines as the
    fit used them, the returns it set aside in grey, the report naming the poses), then the
    estimate page with only the denoised surface (and p_S with its normal) shown."""
    from echogui.core.calibration import CalibrationParams, calibrate, check_pose_diversity
    from echogui.devices.sim.capture import SimOptions, simulate_calibration
    from echogui.workflow.calibrate import CalibrationRun, board_points_B, set_aside_points_B

    w = sh.window
    wz = w.wizard
    from echogui.devices.sim.scene import default_phantom_name

    w.open_session(offline_session(tmp / "sessions", phantom=default_phantom_name()).path)
    sh.pump(0.5)
    capture, _truth = simulate_calibration(SimOptions(board_lean_deg=10.0, pose_design="taught", revolutions=5.0))
    result = calibrate(capture, CalibrationParams())
    run = CalibrationRun(result, capture, check_pose_diversity(np.asarray(capture["tcp_poses"])),
                         board_points_B(capture, result.T_C_L, used=result.residual_sample),
                         set_aside_points_B(capture, result))
    if not wz.go_to("calibrate"):
        raise RuntimeError("the calibrate step is not open on the offline session")
    cal = w.pages["calibrate"]
    cal._on_finished(run)  # what the page does when its own run finishes
    pts = np.concatenate([run.board_points_B] + ([run.set_aside_points_B] if run.set_aside_points_B is not None
                                                 else []))
    w.viewport.focus_on(pts, direction=(0.6, -0.8, 0.7))
    # not this scene's: the session's sweeps, and the layout's flat board (this one leans on a
    # table, whose returns it would hide)
    hidden = [k for k in ("raw", "board") if w.viewport.has_layer(k)]
    for k in hidden:
        w.viewport.set_visible(k, False)
    sh.n = 19
    sh.shot("calibrate-clutter-set-aside")
    for k in hidden:
        w.viewport.set_visible(k, True)
    cal.accept_button.click()
    if not wz.go_to("estimate"):
        return
    est = w.pages["estimate"]
    est.run_button.click()
    sh.wait(lambda: not est.busy, 900, "estimate")
    for key, cb in est.toggles.items():
        cb.setChecked(key in ("preprocessed", "probe"))
    r = w.controller.estimate_result
    if r is not None:
        w.viewport.focus_on(np.asarray(r.preprocess.points), radius_m=0.55, direction=(0.9, -0.6, 0.7))
    sh.shot("estimate-denoised-surface")


def estimate_and_review(sh: Shooter, live: bool) -> None:
    w = sh.window
    c, wz = w.controller, w.wizard
    if not wz.go_to("estimate"):
        return
    est = w.pages["estimate"]
    sh.shot("estimate-ready")
    est.run_button.click()
    sh.wait(lambda: len(est._stage_rows) >= 2 or c.pose is not None or not est.busy, 300, "estimate stages")
    sh.shot("estimate-running")
    sh.wait(lambda: not est.busy, 900, "estimate")
    sh.shot("estimate-result")
    for key, cb in est.toggles.items():
        cb.setChecked(key in ("preprocessed", "aligned_template", "probe"))
    sh.shot("estimate-stages-toggled")
    for cb in est.toggles.values():
        cb.setChecked(True)
    if not wz.go_to("review"):
        return
    sh.shot("review")
    rv = w.pages["review"]
    if live and rv.move_button.isEnabled():
        rv.move_button.click()
        sh.wait(lambda: rv.confirm_box is not None or not rv.busy and "review" in c.failures, 60, "the plan")
        sh.pump(0.3)
        if rv.confirm_box is not None:
            sh.shot("review-confirm", screen=True)
            rv.confirm_button.click()
        sh.wait(lambda: c.moved_to_precontact or "review" in c.failures, 180, "move")
        sh.pump(1.0)
        sh.shot("review-at-precontact")


def run_calibration_check(sh: Shooter) -> None:
    """The fast calibration, then the quick check of it: passed, and failed with the LiDAR moved."""
    w = sh.window
    c, wz = w.controller, w.wizard
    sh.connect()
    wz.next()
    cal = w.pages["calibrate"]
    cal.board_placed.setChecked(True)
    cal.run_button.click()
    sh.wait(lambda: not cal.busy and (cal.pending is not None or "calibrate" in c.failures), 600, "calibration")
    if cal.pending is None:
        raise RuntimeError(f"calibration failed: {c.failures}")
    sh.shot("calibrate-fast-report")
    cal.accept_button.click()
    sh.pump(0.5)
    for name, mount in (("calibrate-check-passed", None), ("calibrate-check-failed", "0 0 0 0.5 0 0")):
        if mount:
            c.devices.world.command(f"mount {mount}")
        cal.last_check = None
        cal.check_button.click()
        sh.wait(lambda: not cal.busy and cal.last_check is not None, 120, "quick check")
        for box in list(w.error_boxes):
            box.done(0)
        sh.shot(name)
    c.devices.world.command("mount 0 0 0 0 0 0")
    cal.last_check = None
    cal.check_button.click()
    sh.wait(lambda: not cal.busy and cal.last_check is not None, 120, "quick check")
    wz.next()
    sw = w.pages["sweeps"]
    sw.plan_button.click()
    sh.wait(lambda: sw.plan is not None or not sw.busy, 60, "sweep plan")
    sh.shot("sweeps-planned-bedside-speed")


def run_first_look(sh: Shooter, tmp: Path) -> None:
    """Issue 14's two parts: the Calibrate page's tours drawn before they run (the calibration's
    and the quick check's), and the Sweeps page's first look on a patient lying 13 cm toward
    the feet (tune:0:0): the pass planned and drawn, its confirmation, what it found and the
    sweeps over it."""
    w = sh.window
    c, wz = w.controller, w.wizard
    w.settings.phantom = "tune:0:0"
    w.settings.last_calibration = str(offline_calibration(tmp))
    w.apply_settings(w.settings)
    sh.connect()
    wz.next()
    cal = w.pages["calibrate"]
    cal.board_placed.setChecked(True)
    sh.wait(lambda: cal.tours and not cal._tour_runner.running, 120, "the tours")
    cal.tour_choice.setCurrentIndex(0)
    sh.pump(0.5)
    sh.shot("calibrate-tour-planned")
    cal.tour_choice.setCurrentIndex(1)
    sh.pump(0.5)
    sh.shot("calibrate-check-tour-planned")
    cal.last_check = None
    cal.check_button.click()
    sh.wait(lambda: not cal.busy and cal.last_check is not None, 120, "quick check")
    for box in list(w.error_boxes):
        box.done(0)
    if c.calibration is None:
        cal.reuse_button.click()
    wz.go_to("sweeps")
    sw = w.pages["sweeps"]
    sh.shot("sweeps-before-first-look")
    sw.look_button.click()
    sh.wait(lambda: sw.look_box is not None or not sw.busy and "First look:" in sw.verdict.text(), 60, "look plan")
    sh.shot("sweeps-first-look-confirm", screen=True)
    if sw.look_box is None:
        raise RuntimeError(f"the first look was refused: {sw.verdict.text()}")
    sw.look_confirm_button.click()
    sh.wait(lambda: sw.look is not None or "sweeps" in c.failures, 120, "first look")
    sh.wait(lambda: sw.plan is not None or not sw.busy, 60, "sweep plan")
    sh.shot("sweeps-first-look-found")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=None, help="default docs/screenshots (docs/screenshots/calibration-check)")
    p.add_argument("--offline", action="store_true", help="no simulated world: open a simulated session")
    p.add_argument("--calibration-check", action="store_true", help="only the fast calibration and its quick check")
    p.add_argument("--first-look", action="store_true",
                   help="only the calibration tours drawn and the Sweeps page's first look (docs/screenshots/first-look)")
    p.add_argument("--clutter", action="store_true",
                   help="only the calibration with clutter set aside and the denoised surface (offline)")
    args = p.parse_args(argv)
    reexec_under_xvfb()
    sub = "calibration-check" if args.calibration_check else "first-look" if args.first_look else ""
    out = Path(args.out or (REPO / "docs" / "screenshots" / sub))
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.png"):
        if not args.clutter:
            old.unlink()
    tmp = Path(tempfile.mkdtemp(prefix="echogui-shots-"))
    app, settings = app_settings(tmp)
    settings.evaluation_mode = True
    window = show_window(settings)
    sh = Shooter(app, window, out)
    sh.pump(0.5)
    try:
        if args.calibration_check:
            run_calibration_check(sh)
            return 0
        if args.clutter:
            run_clutter(sh, tmp)
            return 0
        if args.first_look:
            run_first_look(sh, tmp)
            return 0
        if not args.offline:
            run_live(sh, tmp)
        else:
            run_offline(sh, tmp / "sessions")
        window.settings_dialog()
        sh.pump(0.3)
        if window.settings_dlg is not None:
            sh.shot("settings", window.settings_dlg)
            window.settings_dlg.reject()
        bad = tmp / "corrupt-session"
        bad.mkdir()
        (bad / "session.json").write_text("{ this is not json")
        window.open_session(bad)
        sh.shot("error-corrupt-session", screen=True)
    finally:
        window.close()
        sh.pump(0.2)
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"{len(sh.saved)} screenshots in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
