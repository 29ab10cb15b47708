"""The wizard: step list on the left (state icons/colours), pages in a stack, Back / Next.

Steps unlock from the examination's data (`workflow.steps.step_states`), never from the order the
operator clicked in; a locked step cannot be entered.
"""

from __future__ import annotations

from PySide6.QtCore import QSize, Qt, Signal, Slot
from PySide6.QtGui import QBrush, QColor, QFont, QIcon, QPainter, QPixmap
from PySide6.QtWidgets import (
    QHBoxLayout,
    QListWidget,
    QListWidgetItem,
    QPushButton,
    QStackedWidget,
    QVBoxLayout,
    QWidget,
)

from echogui.workflow.steps import STEPS, TITLES, StepState, neighbour, step_states

STATE_COLOURS = {
    StepState.LOCKED: "#adb5bd",
    StepState.READY: "#1c7ed6",
    StepState.DONE: "#2f9e44",
    StepState.FAILED: "#e03131",
}
_SYMBOL_FALLBACK = {StepState.LOCKED: "–", StepState.READY: "", StepState.DONE: "✓", StepState.FAILED: "!"}


def state_icon(state: StepState, size: int = 22) -> QIcon:
    pm = QPixmap(size, size)
    pm.fill(Qt.transparent)
    p = QPainter(pm)
    p.setRenderHint(QPainter.Antialiasing)
    p.setBrush(QBrush(QColor(STATE_COLOURS[state])))
    p.setPen(Qt.NoPen)
    p.drawEllipse(2, 2, size - 4, size - 4)
    p.setPen(QColor("white"))
    f = QFont()
    f.setBold(True)
    f.setPixelSize(int(size * 0.6))
    p.setFont(f)
    p.drawText(pm.rect(), Qt.AlignCenter, _SYMBOL_FALLBACK[state])
    p.end()
    return QIcon(pm)


class Wizard(QWidget):
    current_step_changed = Signal(str)

    def __init__(self, controller, pages: dict, parent: QWidget | None = None):
        super().__init__(parent)
        self.controller = controller
        self.pages = pages  # step -> Page
        self.step_list = QListWidget()
        self.step_list.setIconSize(QSize(22, 22))
        self.step_list.setFixedWidth(190)
        self.step_list.setStyleSheet("QListWidget { font-size: 14px; } QListWidget::item { padding: 8px; }")
        self.stack = QStackedWidget()
        self._items: dict[str, QListWidgetItem] = {}
        for step in STEPS:
            item = QListWidgetItem(TITLES[step])
            item.setData(Qt.UserRole, step)
            self.step_list.addItem(item)
            self._items[step] = item
            self.stack.addWidget(pages[step])
        self.back_button = QPushButton("◀ Back")
        self.next_button = QPushButton("Next ▶")
        nav = QHBoxLayout()
        nav.addWidget(self.back_button)
        nav.addStretch(1)
        nav.addWidget(self.next_button)
        right = QVBoxLayout()
        right.addWidget(self.stack, 1)
        right.addLayout(nav)
        lay = QHBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.step_list)
        lay.addLayout(right, 1)
        self.states: dict[str, tuple[StepState, str]] = {}
        self._current = STEPS[0]
        self.step_list.currentRowChanged.connect(self._on_row_changed)
        self.back_button.clicked.connect(self.back)
        self.next_button.clicked.connect(self.next)
        controller.changed.connect(self.refresh)
        self.refresh()
        self.step_list.setCurrentRow(0)

    # --- state ------------------------------------------------------------------------
    @Slot()
    def refresh(self) -> None:
        c = self.controller
        self.states = step_states(c, c.connected, c.settings)
        for step, (state, why) in self.states.items():
            item = self._items[step]
            item.setIcon(state_icon(state))
            item.setForeground(QBrush(QColor("#868e96" if state == StepState.LOCKED else "#212529")))
            flags = Qt.ItemIsEnabled | Qt.ItemIsSelectable
            item.setFlags(flags if state != StepState.LOCKED else Qt.ItemIsEnabled)
            item.setToolTip(f"{state.value}" + (f": {why}" if why else ""))
        self._update_nav()

    def state(self, step: str) -> StepState:
        return self.states[step][0]

    def is_unlocked(self, step: str) -> bool:
        return self.state(step) != StepState.LOCKED

    @property
    def current_step(self) -> str:
        return self._current

    @property
    def current_page(self):
        return self.pages[self._current]

    # --- navigation -------------------------------------------------------------------
    def go_to(self, step: str) -> bool:
        """Show `step` if it is unlocked; returns whether the wizard is now on it."""
        if step not in self.pages or not self.is_unlocked(step):
            self.step_list.setCurrentRow(STEPS.index(self._current))
            return False
        if step != self._current:
            self.pages[self._current].on_leave()
            self._current = step
            self.stack.setCurrentWidget(self.pages[step])
            self.pages[step].on_enter()
            self.current_step_changed.emit(step)
        self.step_list.setCurrentRow(STEPS.index(step))
        self._update_nav()
        return True

    def _neighbour(self, direction: int) -> str | None:
        return neighbour(self._current, direction, self.is_unlocked)

    @Slot()
    def next(self) -> bool:
        s = self._neighbour(+1)
        return self.go_to(s) if s else False

    @Slot()
    def back(self) -> bool:
        s = self._neighbour(-1)
        return self.go_to(s) if s else False

    @Slot(int)
    def _on_row_changed(self, row: int) -> None:
        if row < 0:
            return
        step = STEPS[row]
        if step != self._current:
            self.go_to(step)

    def _update_nav(self) -> None:
        self.back_button.setEnabled(self._neighbour(-1) is not None)
        self.next_button.setEnabled(self._neighbour(+1) is not None)
