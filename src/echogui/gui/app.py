"""`echogui` without a sub-command: the operator application.

Creates the QApplication, loads the remembered settings, installs an excepthook (a bug
becomes a logged error and a dialog, never a traceback in the operator's face), and on
exit stops every worker, the devices and the simulated world the Connect step started.
"""

from __future__ import annotations

import argparse
import logging
import sys
import traceback
from pathlib import Path

log = logging.getLogger("echogui.gui")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="echogui", description="The echogui operator application.")
    p.add_argument("session", nargs="?", help="open this session folder offline")
    p.add_argument("--profile", choices=("simulated", "hardware"), help="device profile for this run")
    p.add_argument("--serial-port", help="RPLIDAR C1 serial port (hardware profile)")
    p.add_argument("--robot-host", help="UR5e IP address (hardware profile)")
    p.add_argument("--sessions-dir", help="where new sessions are created")
    p.add_argument("--connect", action="store_true", help="connect the devices at start")
    p.add_argument("--log-level", default="INFO")
    return p


def install_excepthook(window) -> None:
    """Uncaught exceptions in slots: log the traceback, show one clear message, keep running."""
    previous = sys.excepthook

    def hook(exc_type, exc, tb):
        if issubclass(exc_type, KeyboardInterrupt):
            previous(exc_type, exc, tb)
            return
        log.error("unexpected error:\n%s", "".join(traceback.format_exception(exc_type, exc, tb)))
        try:
            window.show_error("Unexpected error", f"{exc_type.__name__}: {exc}\n(details are in the session log)")
        except Exception:
            previous(exc_type, exc, tb)

    sys.excepthook = hook


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from echogui.workflow.estimator_service import EstimatorService

    # first: the estimator loads its atlases while Qt, the window and the devices come up
    estimator = None if args.session else EstimatorService().start()
    from PySide6.QtWidgets import QApplication

    from echogui.gui.main_window import MainWindow
    from echogui.gui.settings import load_settings, save_settings

    app = QApplication.instance() or QApplication(sys.argv[:1])
    app.setOrganizationName("echogui")
    app.setApplicationName("echogui")
    settings = load_settings()
    for key in ("profile", "serial_port", "robot_host", "sessions_dir"):
        val = getattr(args, key)
        if val:
            setattr(settings, key, val)
    save_settings(settings)
    window = MainWindow(settings, estimator=estimator)
    install_excepthook(window)
    window.show()
    if args.session:
        window.open_session(Path(args.session))
    elif args.connect:
        window.pages["connect"].start_connect()
    try:
        code = app.exec()
    finally:
        window.shutdown()  # workers, devices and the simulated world stop here even on error
    return int(code)


if __name__ == "__main__":
    raise SystemExit(main())
