"""What every wizard page shares: the controller, the shared viewport, its task runners."""

from __future__ import annotations

from typing import Callable

from PySide6.QtCore import Qt
from PySide6.QtWidgets import QLabel, QMessageBox, QPushButton, QVBoxLayout, QWidget

from echogui.gui.workers import TaskRunner
from echogui.workflow.move import NO_SCAN_TO_RETREAT, retreat_distance, tcp_now


class Page(QWidget):
    step = ""
    title = ""
    help_text = ""

    def __init__(self, controller, viewport=None, parent: QWidget | None = None):
        super().__init__(parent)
        self.controller = controller
        self.viewport = viewport
        self._runners: list[TaskRunner] = []
        self.layout_ = QVBoxLayout(self)
        head = QLabel(f"<h2>{self.title}</h2>")
        self.layout_.addWidget(head)
        if self.help_text:
            help_label = QLabel(self.help_text)
            help_label.setWordWrap(True)
            help_label.setStyleSheet("color: #555;")
            self.layout_.addWidget(help_label)
        self.retreat_box: QMessageBox | None = None  # open while asking to retreat from the body
        self.retreat_confirm_button: QPushButton | None = None

    def runner(self, name: str, **slots) -> TaskRunner:
        """A task runner of this page, its signals (progress, data, finished, failed,
        cancelled, done) connected to the slots given by those names."""
        r = TaskRunner(f"{self.step}-{name}", self)
        for signal, slot in slots.items():
            getattr(r, signal).connect(slot)
        self._runners.append(r)
        return r

    @property
    def busy(self) -> bool:
        return any(r.running for r in self._runners)

    def start_clear_of_the_body(self, what: str, start) -> None:
        """Call `start(retreat)`: at once with retreat=False when the probe is clear of the
        patient; near the patient (e.g. at the pre-contact pose, where the gate refuses every
        transfer) only after the operator confirms a retreat along the probe axis (the default
        button is Cancel), with retreat=True."""
        c = self.controller
        params = c.settings.acquisition_params()
        d = retreat_distance(c.devices, tcp_now(c.devices, c.last_tcp), params)
        if d == 0.0:
            start(False)
            return
        if d is None:
            c.error.emit(f"Cannot start {what}", "The probe is near the patient and backing out along its axis "
                         "does not reach a safe height: move it clear on the pendant, then start again.")
            return
        if c.surface_points() is None:
            c.error.emit(f"Cannot start {what}", NO_SCAN_TO_RETREAT)
            return
        speed = 1000.0 * params.retreat_speed_m_s

        def answered(confirmed: bool) -> None:
            self.retreat_box = None
            if confirmed:
                start(True)
            else:
                c.message.emit("Not started: the probe stays where it is")

        self.retreat_box, self.retreat_confirm_button = self.ask(
            QMessageBox.Warning, "Retreat first?",
            "The probe is near the patient (for instance at the pre-contact pose), where the safety envelope refuses "
            f"the transfer to {what}.\n\nThe robot will first back out {d * 1000:.0f} mm along the probe axis at "
            f"{speed:.0f} mm/s to a safe height, then start {what}.\n\n"
            "Is the path clear? STOP (Esc / Space) halts the robot.", "Retreat and start", answered)

    def ask(self, icon, title: str, text: str, accept: str,
            on_answer: Callable[[bool], None]) -> tuple[QMessageBox, QPushButton]:
        """A question whose default button is Cancel; window-modal but not blocking (the event
        loop, and STOP, keep running). `on_answer(confirmed)` when it closes."""
        box = QMessageBox(icon, title, text, QMessageBox.Cancel, self)
        button = box.addButton(accept, QMessageBox.AcceptRole)
        box.setDefaultButton(QMessageBox.Cancel)

        def finished(_code: int) -> None:
            confirmed = box.clickedButton() is button
            box.deleteLater()
            on_answer(confirmed)

        box.finished.connect(finished)
        box.open()
        return box, button

    def report_failure(self, title: str, message: str, label: QLabel, text: str) -> None:
        """This step failed: `text` on the page's `label`, the step marked failed, the window told."""
        label.setText(f"{text}: {message}")
        self.controller.set_failed(self.step, message)
        self.controller.error.emit(title, message)

    def on_enter(self) -> None:
        """Called when the page becomes current: refresh from the controller, set the view."""

    def on_leave(self) -> None:
        """Called when another page becomes current."""

    def on_stop(self) -> None:
        """STOP was pressed (robot already told to stop): cancel this page's tasks."""
        for r in self._runners:
            if r.running:
                r.cancel()

    def shutdown(self) -> None:
        for r in self._runners:
            r.wait()


def wrapped_label(text: str = "") -> QLabel:
    """A label for messages of any length: wraps instead of widening the window."""
    label = QLabel(text)
    label.setWordWrap(True)
    label.setTextInteractionFlags(Qt.TextSelectableByMouse)
    return label


class ThrottledText:
    """Sets a label's text at most `hz` times a second; the last text always lands.

    Texts that change with every LiDAR block or robot sample would otherwise repaint 10-500
    times a second; an operator cannot read that fast, and each repaint is main-thread time the
    event loop (STOP included) waits for. (With the old QOpenGLWidget view every repaint was a
    full-window composition of 10-40 ms; the native VTK widget made it ~1 ms, the coalescing
    stays because it costs nothing.)"""

    def __init__(self, label: QLabel, hz: float = 3.0):
        from PySide6.QtCore import QTimer

        self.label = label
        self._pending: str | None = None
        self._timer = QTimer(label)
        self._timer.setSingleShot(True)
        self._timer.setInterval(int(1000 / hz))
        self._timer.timeout.connect(self.flush)

    def set(self, text: str) -> None:
        self._pending = text
        if not self._timer.isActive():
            self.flush()
            self._timer.start()  # the next change waits for the interval

    def flush(self) -> None:
        if self._pending is not None:
            self.label.setText(self._pending)
            self._pending = None

    def stop(self) -> None:
        self._timer.stop()
        self.flush()
