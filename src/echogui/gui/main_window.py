"""The main window: menus, error banner, wizard + 3D view, device status, the STOP control."""

from __future__ import annotations

import logging
from functools import partial
from pathlib import Path

import numpy as np
from PySide6.QtCore import Qt, Signal, Slot
from PySide6.QtGui import QAction, QKeySequence, QShortcut
from PySide6.QtWidgets import (
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QMessageBox,
    QPushButton,
    QSplitter,
    QToolButton,
    QVBoxLayout,
    QWidget,
)

from echogui.core import phantoms
from echogui.core.errors import InputError
from echogui.core.geometry import transform_points
from echogui.core.planning import DEFAULT_LAYOUT, NOMINAL_T_C_L
from echogui.core.session import Session
from echogui.devices.safety import SafetyConfig, SafetyEnvelope
from echogui.report.pdf import write_report
from echogui.gui.pages.calibrate import CalibratePage
from echogui.gui.pages.connect import ConnectPage
from echogui.gui.pages.estimate import EstimatePage
from echogui.gui.pages.marker import MarkerPage
from echogui.gui.pages.review import ReviewPage
from echogui.gui.pages.sweeps import SweepsPage
from echogui.gui.session_controller import SessionController
from echogui.gui.settings import SettingsDialog, load_settings, save_settings
from echogui.gui.status import StatusArea
from echogui.gui.workers import Step, TaskRunner
from echogui.gui.wizard import Wizard
from echogui.workflow.calibrate import board_points_B
from echogui.workflow.settings import AppSettings
from echogui.workflow.status import DeviceStatus

log = logging.getLogger(__name__)

STOP_STYLE = ("QPushButton { background: #e03131; color: white; font-size: 22px; font-weight: bold; "
              "border-radius: 8px; padding: 10px 28px; } QPushButton:pressed { background: #a51111; }")


class MainWindow(QMainWindow):
    stop_requested = Signal()

    def __init__(self, settings: AppSettings | None = None, with_viewport: bool = True, estimator=None):
        super().__init__()
        self.setObjectName("echogui-main")
        self.setWindowTitle("echogui — initial probe pose")
        self.settings = settings if settings is not None else load_settings()
        self.controller = SessionController(self.settings, self)
        # the warm estimator process the app started at launch (workflow.estimator_service);
        # None: each Estimate runs in a fresh child process
        self.controller.estimator = estimator
        self.viewport = None
        if with_viewport:
            from echogui.gui.viewport import Viewport

            self.viewport = Viewport(self)
        self.error_boxes: list[QMessageBox] = []
        self._closed = False

        # Pages share one controller and one viewport.
        v = self.viewport
        self.pages = {
            "connect": ConnectPage(self.controller, v),
            "calibrate": CalibratePage(self.controller, v),
            "sweeps": SweepsPage(self.controller, v),
            "marker": MarkerPage(self.controller, v),
            "estimate": EstimatePage(self.controller, v),
            "review": ReviewPage(self.controller, v),
        }
        self.wizard = Wizard(self.controller, self.pages)

        # Banner for errors: stays until dismissed, so a message is not missed.
        self.banner = QWidget()
        self.banner.setObjectName("banner")
        self.banner.setStyleSheet("#banner { background: #ffe3e3; border: 1px solid #e03131; }")
        bl = QHBoxLayout(self.banner)
        bl.setContentsMargins(8, 4, 8, 4)
        self.banner_label = QLabel()
        self.banner_label.setWordWrap(True)
        self.banner_label.setTextInteractionFlags(Qt.TextSelectableByMouse)
        dismiss = QToolButton()
        dismiss.setText("✕")
        dismiss.clicked.connect(self.banner.hide)
        bl.addWidget(self.banner_label, 1)
        bl.addWidget(dismiss)
        self.banner.hide()

        self.session_label = QLabel("No session")
        self.session_label.setStyleSheet("color: #495057;")

        splitter = QSplitter(Qt.Horizontal)
        splitter.addWidget(self.wizard)
        if v is not None:
            splitter.addWidget(v)
            splitter.setStretchFactor(0, 0)
            splitter.setStretchFactor(1, 1)
            splitter.setSizes([720, 900])

        self.status_area = StatusArea()
        self.stop_button = QPushButton("STOP")
        self.stop_button.setStyleSheet(STOP_STYLE)
        self.stop_button.setToolTip("Halt robot motion now (Esc or Space)")
        self.stop_button.setFocusPolicy(Qt.NoFocus)  # Space must never "click" another focused button
        self.stop_button.clicked.connect(self.emergency_stop)
        bottom = QHBoxLayout()
        bottom.addWidget(self.status_area, 1)
        bottom.addWidget(self.stop_button)

        central = QWidget()
        lay = QVBoxLayout(central)
        lay.addWidget(self.banner)
        lay.addWidget(self.session_label)
        lay.addWidget(splitter, 1)
        lay.addLayout(bottom)
        self.setCentralWidget(central)

        # STOP everywhere: application-wide shortcuts, not tied to the focused widget.
        self.stop_shortcuts = []
        for key in (Qt.Key_Escape, Qt.Key_Space):
            sc = QShortcut(QKeySequence(key), self)
            sc.setContext(Qt.ApplicationShortcut)
            sc.activated.connect(self.emergency_stop)
            self.stop_shortcuts.append(sc)

        self._build_menus()
        self._export_runner = TaskRunner("export", self)
        self._export_runner.finished.connect(self._on_exported)
        self._export_runner.failed.connect(partial(self.show_error, "Export failed"))
        # the report in a child process: its off-screen render and matplotlib stay out of the window's
        self._report_runner = TaskRunner("report", self)
        self._report_runner.finished.connect(self._on_report_written)
        self._report_runner.failed.connect(partial(self.show_error, "Report failed"))

        c = self.controller
        c.error.connect(self.show_error)
        c.message.connect(self.show_message)
        c.status.connect(self.status_area.update_status)
        c.status.connect(self._on_status)
        c.robot_pose.connect(self._on_robot_pose)
        c.stop_requested.connect(self.stop_requested)
        c.session_changed.connect(self._on_session_changed)
        c.cloud_changed.connect(self._on_cloud_changed)
        c.devices_changed.connect(self._on_devices_changed)
        self.pages["connect"].open_session_requested.connect(self.open_session_dialog)
        self.pages["review"].export_requested.connect(self.export_dialog)
        self.pages["review"].report_requested.connect(self.report_dialog)
        self._setup_scene()
        self.resize(1600, 1000)
        self.statusBar().showMessage("Ready. Start with Connect, or File → Open session to review an old one.")

    # --- menus --------------------------------------------------------------------------
    def _build_menus(self) -> None:
        m = self.menuBar().addMenu("&File")
        self.action_new = QAction("&New session", self, triggered=self.new_session)
        self.action_open = QAction("&Open session…", self, shortcut=QKeySequence.Open,
                                   triggered=self.open_session_dialog)
        self.recent_menu = m.addMenu("Open &recent")
        self.recent_menu.aboutToShow.connect(self._fill_recent)
        self.action_export = QAction("&Export session…", self, triggered=self.export_dialog)
        self.action_report = QAction("Export &report (PDF)…", self, triggered=self.report_dialog)
        self.action_quit = QAction("&Quit", self, shortcut=QKeySequence.Quit, triggered=self.close)
        m.addAction(self.action_new)
        m.addAction(self.action_open)
        m.addMenu(self.recent_menu)
        m.addAction(self.action_export)
        m.addAction(self.action_report)
        m.addSeparator()
        m.addAction(self.action_quit)
        t = self.menuBar().addMenu("&Tools")
        self.action_settings = QAction("&Settings…", self, triggered=self.settings_dialog)
        t.addAction(self.action_settings)
        vm = self.menuBar().addMenu("&View")
        vm.addAction(QAction("Reset camera", self, triggered=self._reset_camera))
        self._fill_recent()

    @Slot()
    def _fill_recent(self) -> None:
        self.recent_menu.clear()
        recent = [r for r in self.settings.recent_sessions if Path(r).is_dir()]
        if not recent:
            a = self.recent_menu.addAction("(none)")
            a.setEnabled(False)
        for r in recent:
            self.recent_menu.addAction(r, partial(self.open_session, r))

    # --- scene ---------------------------------------------------------------------------
    def _setup_scene(self) -> None:
        """Bed and calibration board where the work-cell layout puts them, and the safety plane."""
        v = self.viewport
        if v is None:
            return
        layout = self._layout()
        bed, board = phantoms.load_bed(), phantoms.load_board()
        v.show_bed(transform_points(layout.T_B_bed, bed.vertices), bed.faces)
        v.show_mesh("board", transform_points(layout.board_T_B, board.vertices), board.faces, color="#d9c8a9")
        self._show_safety_plane(self.controller.devices.envelope if self.controller.devices else None)
        v.view_isometric()

    def _layout(self):
        """The work cell: the connected devices', else the default the simulated world uses."""
        d = self.controller.devices
        return d.layout if d is not None else DEFAULT_LAYOUT

    def _show_safety_plane(self, envelope: SafetyEnvelope | None) -> None:
        """The head-side plane of the gate in use (before Connect: the work cell's)."""
        if self.viewport is None:
            return
        cfg = envelope.config if envelope is not None else SafetyConfig(**self._layout().safety_hints())
        self.viewport.show_safety_plane(np.asarray(cfg.head_plane_point_m, float),
                                        np.asarray(cfg.head_plane_normal, float))

    @Slot()
    def _reset_camera(self) -> None:
        if self.viewport is not None:
            self.viewport.view_isometric()

    @Slot()
    def _on_cloud_changed(self) -> None:
        v = self.viewport
        if v is None:
            return
        pts = self.controller.raw_points
        for layer in ("preprocessed", "aligned_template", "probe", "live", "plan"):
            v.clear_layer(layer)
        if pts is None:
            v.clear_layer("raw")
            return
        v.set_points("raw", pts, pickable=True, point_size=2)
        v.reset_camera()

    @Slot()
    def _on_devices_changed(self) -> None:
        d = self.controller.devices
        if d is None:
            self.status_area.lidar_health = None
            self.status_area.show_disconnected()
            if self.viewport is not None:
                for layer in ("tcp", "scan_plane", "paths", "robot", "plan"):
                    self.viewport.clear_layer(layer)
        else:
            self.status_area.lidar_health = d.lidar_health.status_name
            self._setup_scene()

    @Slot(object)
    def _on_status(self, snap: DeviceStatus) -> None:
        v = self.viewport
        T = None if snap.robot is None else snap.robot.T_B_C
        if v is None or T is None:
            return
        cal = self.controller.calibration
        # before a calibration the scan fan is drawn with the CAD mount (core.planning)
        T_C_L = np.asarray(cal.T_C_L) if cal is not None else NOMINAL_T_C_L
        v.show_tcp(T, T_C_L)
        if snap.robot.q is not None:
            v.show_robot(snap.robot.q)

    @Slot(object)
    def _on_robot_pose(self, pose) -> None:
        """The arm and the TCP frame at the pose rate (20 Hz while it moves)."""
        v = self.viewport
        if v is None:
            return
        cal = self.controller.calibration
        v.show_tcp(pose.T_B_C, np.asarray(cal.T_C_L) if cal is not None else NOMINAL_T_C_L)
        v.show_robot(pose.q)

    # --- sessions ------------------------------------------------------------------------
    @Slot()
    def _on_session_changed(self) -> None:
        s = self.controller.session
        if self.viewport is not None:
            # what the previous examination drew does not belong to this one
            for layer in ("paths", "live", "calibration_lines", "calibration_set_aside", "marker", "preprocessed",
                          "aligned_template", "probe", "plan"):
                self.viewport.clear_layer(layer)
            cap, cal = self.controller.calibration_capture, self.controller.calibration
            if cap is not None and cal is not None:
                self.viewport.set_points("calibration_lines", board_points_B(cap, cal.T_C_L),
                                         point_size=2)
        if s is None:
            self.session_label.setText("No session")
        else:
            mode = "offline (view, re-pick, reprocess, export)" if self.controller.offline else "live"
            self.session_label.setText(f"Session {s.path}  —  {mode}")
        self.setWindowTitle(f"echogui — {s.path.name}" if s is not None else "echogui — initial probe pose")

    @Slot()
    def new_session(self) -> None:
        if self._any_busy():
            self.show_error("Busy", "Wait for the running task to finish (or STOP it) first.")
            return
        try:
            self.controller.session = None
            self.controller.offline = False
            self.controller.ensure_session()
        except Exception as exc:
            self.show_error("Cannot create a session", str(exc))

    @Slot()
    def open_session_dialog(self) -> None:
        path = QFileDialog.getExistingDirectory(self, "Open session folder", self.settings.sessions_dir)
        if path:
            self.open_session(path)

    def open_session(self, path: str | Path) -> bool:
        """Open a session folder offline; a bad folder gives a clear message, the app stays as it was."""
        if self._any_busy():
            self.show_error("Busy", "Wait for the running task to finish (or STOP it) before opening a session.")
            return False
        try:
            problems = self.controller.open_session(path)
        except (InputError, OSError, ValueError, KeyError) as exc:
            log.warning("cannot open session %s: %s", path, exc)
            self.show_error("Cannot open the session", str(exc))
            return False
        save_settings(self.settings)
        if problems:
            self.show_error("Session opened with problems",
                            "Some files were left out:\n" + "\n".join(problems))
        else:
            self.show_message(f"Opened {path}")
        # Land on the most useful step for what the session holds.
        for step in ("review", "estimate", "marker", "sweeps", "calibrate"):
            if self.wizard.state(step).value == "ready" or (step == "review" and self.controller.pose is not None):
                if self.wizard.go_to(step):
                    break
        return True

    @Slot()
    def export_dialog(self) -> None:
        s = self.controller.session
        if s is None:
            self.show_error("Nothing to export", "Open or record a session first.")
            return
        dest = QFileDialog.getExistingDirectory(self, "Export the session into…", str(Path.home()))
        if dest:
            self.export_session(dest)

    def export_session(self, dest_dir: str | Path) -> None:
        src = Path(self.controller.session.path)
        dest = Path(dest_dir) / src.name
        self._export_runner.start(partial(_copy_session, src, dest))

    @Slot(object)
    def _on_exported(self, dest) -> None:
        self.show_message(f"Session exported to {dest}")

    @Slot()
    def report_dialog(self) -> None:
        s = self.controller.session
        if s is None:
            self.show_error("No report to make", "Open or record a session first.")
            return
        default = str(Path.home() / f"echogui-report-{s.path.name}.pdf")
        dest, _ = QFileDialog.getSaveFileName(self, "Export the examination report", default, "PDF (*.pdf)")
        if dest:
            self.export_report(dest)

    def export_report(self, dest: str | Path) -> None:
        """Write the session's examination report (`echogui.report`) to `dest`, in the background."""
        s = self.controller.session
        if s is None or self._report_runner.running:
            return
        dest = Path(dest)
        if dest.suffix.lower() != ".pdf":
            dest = dest.with_suffix(".pdf")
        self.statusBar().showMessage("Writing the examination report…")
        self._report_runner.start(Step(write_report, str(s.path), str(dest), in_child=True))

    @Slot(object)
    def _on_report_written(self, dest) -> None:
        self.show_message(f"Examination report written to {dest}")

    # --- settings ------------------------------------------------------------------------
    @Slot()
    def settings_dialog(self) -> None:
        dlg = SettingsDialog(self.settings, self)
        dlg.finished.connect(partial(self._on_settings_done, dlg))
        self.settings_dlg = dlg
        dlg.open()

    def _on_settings_done(self, dlg: SettingsDialog, code: int) -> None:
        if code == SettingsDialog.Accepted:
            self.apply_settings(dlg.result_settings())
        dlg.deleteLater()
        self.settings_dlg = None

    def apply_settings(self, new: AppSettings) -> None:
        changed_profile = new.profile != self.settings.profile
        for k, val in vars(new).items():
            setattr(self.settings, k, val)
        save_settings(self.settings)
        if changed_profile and self.controller.connected:
            self.show_message("Profile changed: disconnect and connect again to use it")
        for p in self.pages.values():
            if hasattr(p, "_refresh"):
                p._refresh()
        self.controller.changed.emit()

    # --- STOP, messages, errors ---------------------------------------------------------------
    @Slot()
    def emergency_stop(self) -> None:
        self.controller.emergency_stop()  # emits stop_requested
        for p in self.pages.values():
            p.on_stop()
        self.statusBar().showMessage("STOP — robot motion halted", 10000)

    @Slot(str)
    def show_message(self, text: str) -> None:
        """Progress news; it also retires an earlier error banner (the operator moved on)."""
        self.statusBar().showMessage(text, 8000)
        self.banner.hide()

    @Slot(str, str)
    def show_error(self, title: str, message: str) -> None:
        """Status bar + banner + a non-blocking dialog; the app stays usable."""
        log.error("%s: %s", title, message)
        self.statusBar().showMessage(f"{title}: {message.splitlines()[0] if message else ''}", 15000)
        self.banner_label.setText(f"<b>{title}</b> — {message}".replace("\n", "<br>"))
        self.banner.show()
        if self._closed:
            return
        shown = [b for b in self.error_boxes if b.isVisible()]
        if shown:
            # One fault often arrives twice (the status monitor sees the LiDAR go, then the sweep
            # ends because of it): add to the dialog on screen rather than stack a second one.
            box = shown[-1]
            entry = f"{title}: {message}"
            if entry not in box.text() and message != box.property("first_message"):
                box.setText(f"{box.text()}\n\n{entry}")
                n = int(box.property("count") or 1) + 1
                box.setProperty("count", n)
                box.setWindowTitle(f"{box.property('first_title')} (+{n - 1} more)")
            box.raise_()
            return
        box = QMessageBox(QMessageBox.Warning, title, message, QMessageBox.Ok, self)
        box.setProperty("first_title", title)
        box.setProperty("first_message", message)
        box.setAttribute(Qt.WA_DeleteOnClose)
        # Not modal: STOP (button and shortcuts) must keep working while a message is shown.
        box.setWindowModality(Qt.NonModal)
        box.finished.connect(partial(self._forget_box, box))
        self.error_boxes.append(box)
        box.show()

    def _forget_box(self, box, *_):
        if box in self.error_boxes:
            self.error_boxes.remove(box)

    # --- teardown ------------------------------------------------------------------------
    def _any_busy(self) -> bool:
        return any(p.busy for p in self.pages.values())

    def shutdown(self) -> None:
        """Stop every worker, close devices and the simulated world, finalize VTK. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for box in list(self.error_boxes):
            box.done(0)
        self.controller.stop_event.set()
        for p in self.pages.values():
            p.shutdown()
        self._export_runner.wait()
        self._report_runner.wait()
        self.controller.shutdown()
        if self.controller.estimator is not None:
            self.controller.estimator.close()
        self.status_area.tcp_text.stop()
        if self.viewport is not None:
            self.viewport.close_viewport()
        try:
            save_settings(self.settings)
        except Exception:
            log.exception("could not save settings")

    def closeEvent(self, event) -> None:  # noqa: N802 - Qt name
        self.shutdown()
        super().closeEvent(event)


def _copy_session(src: Path, dest: Path, ctx) -> Path:
    # Only the session's own listed files: a symlink in the folder is never followed out.
    return Session.open(src, strict=False).copy_to(dest)
