"""ur_rtde's command clients (RTDEControlInterface, DashboardClient) in a child process of
their own, behind a small command channel.

Why: ur_rtde's control client can abort the whole process (std::terminate from its
reconnect thread when it meets a reset peer), and in the app's process that abort took the
GUI and the open session with it. In a child, an abort is a robot fault the app reports:
`ControlClient` notices the child's end (a thread waits on it), calls `on_exit`, and every
later call raises RobotDisconnected. The state stream is not here: our own RTDE reader
(`rtde_stream`) runs in the app's process, as before, so state and safety bits never
cross the channel.

The channel: one socketpair, one JSON object per line each way, one request at a time
(a lock). Requests name a target ("control" | "dashboard"), a method from a fixed list
(nothing else can be called: no eval, no pickle) and its arguments; replies carry "ok" and
the value, or "error" with ur_rtde's message. The child exits when the socket closes (the
app closed it, or died).

    python -m echogui.devices.robot.control_process --fd N --host H --frequency F --slack S
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from echogui.devices.robot.errors import RobotConnectionError, RobotDisconnected, RobotError

CONTROL_METHODS = frozenset({"moveL", "moveJ", "stopL", "stopJ", "isConnected", "isProgramRunning",
                             "reuploadScript", "stopScript", "getForwardKinematics", "disconnect",
                             "setWatchdog", "kickWatchdog"})
DASHBOARD_METHODS = frozenset({"closeSafetyPopup", "unlockProtectiveStop", "powerOn", "brakeRelease",
                               "disconnect"})
_PR_SET_TIMERSLACK = 29
MAX_LINE = 1 << 20


def _prctl(option: int, value: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(option, ctypes.c_ulong(value), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


# ---------------------------------------------------------------------- the child
def _serve(sock: socket.socket, host: str, frequency_hz: float, slack_s: float) -> int:
    f = sock.makefile("rwb", buffering=0)

    def send(obj) -> None:
        f.write((json.dumps(obj) + "\n").encode())

    try:
        import dashboard_client  # noqa: PLC0415 - C++ modules, only in this process
        import rtde_control

        if slack_s > 0:  # inherited by the receive thread the constructor starts
            _prctl(_PR_SET_TIMERSLACK, int(slack_s * 1e9))
        control = rtde_control.RTDEControlInterface(host, frequency=frequency_hz,
                                                    flags=rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT)
        dashboard = dashboard_client.DashboardClient(host)
        dashboard.connect()
    except Exception as exc:  # noqa: BLE001 - ur_rtde raises RuntimeError with its own text
        send({"ready": False, "error": str(exc) or type(exc).__name__})
        return 2
    send({"ready": True, "pid": os.getpid()})
    targets = {"control": (control, CONTROL_METHODS), "dashboard": (dashboard, DASHBOARD_METHODS)}
    while True:
        line = f.readline(MAX_LINE)
        if not line:
            return 0  # the app closed the channel (or died)
        try:
            req = json.loads(line)
            if req.get("quit"):
                _quit(control, dashboard)
                send({"id": req.get("id"), "ok": True, "value": None})
                return 0
            if req.get("method") == "async_status":
                st = control.getAsyncOperationProgressEx()
                value = [bool(st.isAsyncOperationRunning()), int(st.operationId())]
            else:
                obj, allowed = targets[req["target"]]
                if req["method"] not in allowed:
                    raise ValueError(f"{req['method']!r} is not a command of the channel")
                value = getattr(obj, req["method"])(*req.get("args", ()), **req.get("kwargs", {}))
            send({"id": req.get("id"), "ok": True, "value": value})
        except Exception as exc:  # noqa: BLE001 - reported to the caller, the child serves on
            send({"id": req.get("id") if isinstance(req, dict) else None, "ok": False,
                  "error": str(exc) or type(exc).__name__})


def _quit(control, dashboard) -> None:
    """Disconnect both clients, but never wait long: ur_rtde's disconnect can block on its
    own reconnect thread; the process exit closes the sockets anyway."""
    def work():
        for obj in (control, dashboard):
            try:
                obj.disconnect()
            except Exception:  # noqa: BLE001 - already gone
                pass

    t = threading.Thread(target=work, daemon=True)
    t.start()
    t.join(1.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="ur_rtde command clients behind a JSON-lines channel")
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--host", required=True)
    ap.add_argument("--frequency", type=float, default=125.0)
    ap.add_argument("--slack", type=float, default=0.0)
    args = ap.parse_args(argv)
    # No PR_SET_PDEATHSIG: it fires when the *thread* that spawned us ends (the GUI connects
    # from a worker thread). The parent's death closes the socket, and EOF ends us instead.
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C in a terminal is the app's to handle
    sock = socket.socket(fileno=args.fd)
    try:
        code = _serve(sock, args.host, args.frequency, args.slack)
    except (BrokenPipeError, ConnectionResetError):
        code = 0
    sys.stdout.flush()
    os._exit(code)  # no interpreter teardown: ur_rtde's destructors may wait on its threads


# ---------------------------------------------------------------------- the app's side
class ControlClient:
    """The app's end of the channel. `start()` spawns the child and waits for its clients to
    connect; `call(target, method, *args, **kwargs)` runs one command there and returns its
    value (RobotError with ur_rtde's message if it raised; RobotDisconnected if the child
    is gone or does not answer within the call's timeout, then the child is killed).
    `on_exit(description)` is called once, from a watcher thread, when the child ends
    without `close()`."""

    def __init__(self, host: str, frequency_hz: float = 125.0, timer_slack_s: float = 0.0, on_exit=None):
        self.host = host
        self.frequency_hz = frequency_hz
        self.timer_slack_s = timer_slack_s
        self.on_exit = on_exit
        self._proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()
        self._next_id = 0
        self._closing = False
        self._dead: str | None = None
        self._exit_lock = threading.Lock()

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def alive(self) -> bool:
        return self._proc is not None and self._dead is None and self._proc.poll() is None

    def start(self, timeout_s: float) -> None:
        parent, child = socket.socketpair()
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "echogui.devices.robot.control_process", "--fd", str(child.fileno()),
                 "--host", self.host, "--frequency", repr(float(self.frequency_hz)),
                 "--slack", repr(float(self.timer_slack_s))],
                pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL, close_fds=True)
        finally:
            child.close()
        self._sock = parent
        threading.Thread(target=self._watch, name=f"ur-control-watch-{self.host}", daemon=True).start()
        try:
            ready = self._read(timeout_s)
        except RobotDisconnected as exc:
            self.close()
            raise RobotConnectionError(f"robot {self.host}: {exc}") from None
        if not ready.get("ready"):
            self.close()
            raise RobotConnectionError(f"robot {self.host}: {ready.get('error', 'control client did not start')}")

    def _watch(self) -> None:
        self._proc.wait()
        if not self._closing:
            self._ended()

    def _ended(self) -> str:
        """Record how the child ended (waiting a moment for its status) and tell on_exit,
        once, whichever of the watcher and a failed call notices first."""
        with self._exit_lock:
            if self._dead is None:
                try:
                    code = self._proc.wait(timeout=1.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    code = self._proc.wait()
                why = (f"killed by {signal.Signals(-code).name}" if code < 0 and -code in signal.Signals._value2member_map_
                       else f"exit status {code}")
                self._dead = f"the robot control process ended ({why})"
                notify = not self._closing and self.on_exit is not None
            else:
                notify = False
        if notify:
            self.on_exit(self._dead)
        return self._dead

    def _read(self, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0:
                self._kill()
                raise RobotDisconnected(f"the robot control process did not answer within {timeout_s:.1f} s")
            self._sock.settimeout(min(left, 0.5))
            try:
                data = self._sock.recv(65536)
            except socket.timeout:
                if self._proc.poll() is not None:
                    raise RobotDisconnected(self._ended()) from None
                continue
            except OSError:
                data = b""
            if not data:
                raise RobotDisconnected(self._ended())
            self._buf += data
            if len(self._buf) > MAX_LINE:
                self._kill()
                raise RobotDisconnected("the robot control process sent garbage")
        line, self._buf = self._buf.split(b"\n", 1)
        return json.loads(line)

    def call(self, target: str, method: str, *args, timeout_s: float = 10.0, **kwargs):
        with self._lock:
            if self._sock is None or self._dead is not None:
                raise RobotDisconnected(f"robot {self.host}: {self._dead or 'not connected'}")
            self._next_id += 1
            req = {"id": self._next_id, "target": target, "method": method, "args": list(args), "kwargs": kwargs}
            try:
                self._sock.sendall((json.dumps(req) + "\n").encode())
            except OSError:
                raise RobotDisconnected(f"robot {self.host}: {self._ended()}") from None
            try:
                reply = self._read(timeout_s)
            except RobotDisconnected as exc:
                raise RobotDisconnected(f"robot {self.host}: {exc}") from None
        if not reply.get("ok"):
            raise RobotError(f"robot {self.host}: {method}: {reply.get('error', '?')}")
        return reply.get("value")

    def abandon(self) -> None:
        """Kill the child now (its connection is known dead); calls in flight and later ones
        raise RobotDisconnected. Quiet: on_exit is not called for it."""
        self._closing = True
        if self._dead is None:
            self._dead = "the robot connection was lost"
        self._kill()

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()

    def close(self, timeout_s: float = 3.0) -> None:
        """Ask the child to end (its clients disconnect there); kill it if it does not."""
        self._closing = True
        if self._sock is not None and self._proc is not None and self._proc.poll() is None:
            try:
                with self._lock:
                    self._sock.sendall(b'{"quit": true}\n')
            except OSError:
                pass
        if self._proc is not None:
            try:
                self._proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=timeout_s)
        if self._sock is not None:
            self._sock.close()
            self._sock = None


if __name__ == "__main__":
    sys.exit(main())
