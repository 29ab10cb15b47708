"""File -> Export report in the window: the PDF is written in the background (a child process),
the window stays usable, and a session can always be reported."""

from __future__ import annotations

import sys
from pathlib import Path

from gui_helpers import make_session

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "report"))
from pdf_pages import pages  # noqa: E402


def test_export_report_from_the_menu_and_the_review_page(window, qtbot, tmp_path):
    s = make_session(tmp_path / "sessions")
    assert window.open_session(s.path)
    assert window.action_report.isEnabled()
    assert window.wizard.go_to("review")
    assert window.pages["review"].report_button.isEnabled()
    out = tmp_path / "out" / "report"  # no suffix: .pdf is added
    out.parent.mkdir()
    window.export_report(out)
    pdf = out.with_suffix(".pdf")
    qtbot.waitUntil(lambda: pdf.exists() or "failed" in window.statusBar().currentMessage(), timeout=120_000)
    assert pdf.exists(), window.statusBar().currentMessage()
    qtbot.waitUntil(lambda: not window._report_runner.running, timeout=10_000)
    assert "report written" in window.statusBar().currentMessage()
    (t1, _), (t2, _) = pages(pdf)
    assert "Examination EX-" in t1 and "p_S (probe point)" in t1 and "not available" in t1
    assert "Coverage of the chest" in t2


def test_no_session_no_report(window, qtbot):
    window.report_dialog()
    assert window.banner.isVisible() and "Open or record a session first" in window.banner_label.text()
