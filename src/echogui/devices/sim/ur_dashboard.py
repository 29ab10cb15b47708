"""The simulated controller's dashboard server (port 29999): one text line in, one out.

`COMMANDS` maps each (lower-case) command to its handler `fn(ctrl, cmd) -> reply`; the
prefix table catches commands with an argument. Handlers run under the controller's lock.
Replies follow Polyscope 5.15's wording, which ur_rtde's DashboardClient parses.
"""

from __future__ import annotations

import socket
import time

from echogui.devices.robot.state import ROBOT_MODE_NAMES, SAFETY_MODE_NAMES

POLYSCOPE_VERSION_LINE = "URSoftware 5.15.0.0 (Jan 01 2024)"
WELCOME = b"Connected: Universal Robots Dashboard Server\n"
MAX_LINE = 4096  # a longer line is not a dashboard command: the connection is closed


def _program_state(c, cmd):
    return f"{'PLAYING' if c.script.playing else 'STOPPED'} {c.program_loaded or '<unnamed>'}"


def _unlock_protective_stop(c, cmd):
    if c.safety_mode == c.SAFETY_PROTECTIVE_STOP:
        if time.monotonic() - c.pstop_time < c.pstop_unlock_delay_s:
            return ("Cannot unlock protective stop until 5s after occurrence. "
                    "Always inspect cause of protective stop before unlocking")
        c.safety_mode = c.SAFETY_NORMAL
        c.fault_reason = ""
    return "Protective stop releasing"


def _power_on(c, cmd):
    if c.safety_mode != c.SAFETY_NORMAL:
        return "Failed to execute: power on"
    if c.robot_mode == c.ROBOT_MODE_POWER_OFF:
        c.robot_mode = c.ROBOT_MODE_IDLE
    return "Powering on"


def _power_off(c, cmd):
    c.stop_motion(fast=True)
    c.script.end_program()
    c.robot_mode = c.ROBOT_MODE_POWER_OFF
    return "Powering off"


def _brake_release(c, cmd):
    if c.robot_mode in (c.ROBOT_MODE_IDLE, 4):
        c.robot_mode = c.ROBOT_MODE_RUNNING
    return "Brake releasing"


def _play(c, cmd):
    if not c.program_loaded:
        return "Failed to execute: play"
    c.script.start_program()
    return "Starting program" if c.script.playing else "Failed to execute: play"


def _stop(c, cmd):
    if c.script.playing:
        c.stop_motion()
        c.script.kill_async_move()
        c.script.end_program()
    return "Stopped"


def _restart_safety(c, cmd):
    c.safety_mode = c.SAFETY_NORMAL
    c.robot_mode = c.ROBOT_MODE_POWER_OFF
    return "Restarting safety"


def _load(c, cmd):
    c.program_loaded = cmd[5:].strip()
    return f"Loading program: {c.program_loaded}"


COMMANDS = {
    "polyscopeversion": lambda c, cmd: POLYSCOPE_VERSION_LINE,
    "get serial number": lambda c, cmd: c.serial_number,
    "get robot model": lambda c, cmd: "UR5",
    "robotmode": lambda c, cmd: f"Robotmode: {ROBOT_MODE_NAMES.get(c.robot_mode, '?')}",
    "safetymode": lambda c, cmd: f"Safetymode: {SAFETY_MODE_NAMES.get(c.safety_mode, '?')}",
    "safetystatus": lambda c, cmd: f"Safetystatus: {SAFETY_MODE_NAMES.get(c.safety_mode, '?')}",
    "programstate": _program_state,
    "running": lambda c, cmd: f"Program running: {'true' if c.script.playing else 'false'}",
    "is in remote control": lambda c, cmd: "true",
    "unlock protective stop": _unlock_protective_stop,
    "close safety popup": lambda c, cmd: "closing safety popup",
    "close popup": lambda c, cmd: "closing popup",
    "power on": _power_on,
    "power off": _power_off,
    "brake release": _brake_release,
    "get loaded program": lambda c, cmd: (f"Loaded program: {c.program_loaded}" if c.program_loaded
                                          else "No program loaded"),
    "play": _play,
    "stop": _stop,
    "pause": lambda c, cmd: "Pausing program",
    "restart safety": _restart_safety,
    "isprogramsaved": lambda c, cmd: f"true {c.program_loaded or '<unnamed>'}",
}
PREFIXES = (
    ("popup", lambda c, cmd: "showing popup"),
    ("load ", _load),
    ("addtolog", lambda c, cmd: "Added log message"),
    ("setuserrole", lambda c, cmd: f"Setting user role: {cmd[12:].strip()}"),
)
CLOSING = {"quit": "Disconnected", "shutdown": "Shutting down"}


def reply(ctrl, cmd: str) -> tuple[str, bool]:
    """(reply line, close the connection after it)."""
    low = cmd.lower()
    if low in CLOSING:
        return CLOSING[low], True
    with ctrl.lock:
        fn = COMMANDS.get(low)
        if fn is None:
            fn = next((f for p, f in PREFIXES if low.startswith(p)), None)
        if fn is not None:
            return fn(ctrl, cmd), False
    return f"could not understand: '{cmd}'", False


def serve(ctrl, sock):
    """One dashboard client, until it quits or the controller closes."""
    sock.settimeout(0.5)
    buf = b""
    try:
        sock.sendall(WELCOME)
        while ctrl.running:
            try:
                data = sock.recv(4096)
            except socket.timeout:
                continue
            if not data:
                break
            buf += data
            if b"\n" not in buf and len(buf) > MAX_LINE:
                return
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                text, close = reply(ctrl, line.decode("utf-8", "replace").strip())
                sock.sendall((text + "\n").encode())
                if close:
                    return
    except OSError:
        pass
    finally:
        try:
            sock.close()
        except OSError:
            pass
