"""What every wizard page shares: the controller, the shared viewport, its task runners."""

from __future__ import annotations

from PySide6.QtCore import Qt, Slot
from PySide6.QtWidgets import QLabel, QMessageBox, QVBoxLayout, QWidget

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
        self.retreat_confirm_button = None
        self._retreat_start = None

    def runner(self, name: str) -> TaskRunner:
        r = TaskRunner(f"{self.step}-{name}", self)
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
        box = QMessageBox(QMessageBox.Warning, "Retreat first?",
                          "The probe is near the patient (for instance at the pre-contact pose), where the safety "
                          f"envelope refuses the transfer to {what}.\n\n"
                          f"The robot will first back out {d * 1000:.0f} mm along the probe axis at {speed:.0f} mm/s "
                          f"to a safe height, then start {what}.\n\n"
                          "Is the path clear? STOP (Esc / Space) halts the robot.", QMessageBox.Cancel, self)
        self.retreat_confirm_button = box.addButton("Retreat and start", QMessageBox.AcceptRole)
        box.setDefaultButton(QMessageBox.Cancel)
        box.finished.connect(self._on_retreat_box_finished)
        self.retreat_box = box
        self._retreat_start = start
        box.open()  # window-modal but not blocking: the event loop (and STOP) keep running

    @Slot(int)
    def _on_retreat_box_finished(self, _code: int) -> None:
        box, self.retreat_box = self.retreat_box, None
        start, self._retreat_start = self._retreat_start, None
        if box is None or start is None:
            return
        confirmed = box.clickedButton() is self.retreat_confirm_button
        box.deleteLater()
        if confirmed:
            start(True)
        else:
            self.controller.message.emit("Not started: the probe stays where it is")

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
