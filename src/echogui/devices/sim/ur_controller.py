"""A simulated UR5e controller that the real ur_rtde clients talk to over loopback sockets.

Ports (fixed by ur_rtde): RTDE 30004, dashboard 29999, script 30003, bound to the loopback
address the caller gives (tests give each controller its own 127.x.y.z so they can run in
parallel). Threads in one process: a 500 Hz control loop (motion, the register handshake of
ur_rtde's control script, state streaming), one acceptor per port and one thread per client.

It must run in a different process from the ur_rtde clients: their pybind constructors hold
the GIL while connecting, so a same-process fake would deadlock. `ControllerProcess` starts
`python -m echogui.devices.sim.ur_controller --host ...` and forwards fault injection over
its stdin; the world process uses `SimulatedURController` directly and reads the kinematic
state (`tcp_pose_at`) to ray-cast the LiDAR.

The parts (see ../../../../../shared/docs/ur-rtde.md):
- `ur_motion`: the arm, moveL (straight TCP line, trapezoid, IK nearest the previous step)
  and moveJ (joint-space trapezoid), and the limits a real controller enforces (tool and
  joint speed, safety planes: a violation is a protective stop);
- `ur_script`: ur_rtde's control script (the register hand-shake and its commands);
- `ur_rtde_server`: RTDE recipes and the 500 Hz stream; `ur_dashboard`: the dashboard;
- here: the modes, the control loop (with the RTDE watchdog ur_rtde can set: a client
  that goes silent stops the program), the sockets, and faults: protective stop (ramp down
  along the path, program ends), emergency stop (fast stop, power off), dropped connections
  (closed or silent), a controller restart, and clearing them. Any exception in a tick
  halts the arm and ends the program with the reason, never the control loop.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from echogui.core.geometry import pose_vector_to_T
from echogui.devices.robot import kinematics as kin
from echogui.devices.robot.state import PoseHistory
from echogui.devices.sim import ur_dashboard
from echogui.devices.sim.ur_motion import ArmMotion, SafetyLimits
from echogui.devices.sim.ur_rtde_server import RTDEServer, state_values
from echogui.devices.sim.ur_script import RUNTIME_PLAYING, RUNTIME_STOPPED, ScriptInterpreter  # noqa: F401

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003

ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 7

# Decelerations of the simulated safety stops: category 2 (protective) ramps down along the
# path, category 1 (e-stop) stops within a few tens of milliseconds.
PROTECTIVE_STOP_DEC_LINEAR = 3.0  # m/s² (rad/s² for pure rotations)
PROTECTIVE_STOP_DEC_JOINT = 10.0  # rad/s²
ESTOP_DEC_FACTOR = 20.0


class SimulatedURController:
    """UR5e controller on `host` (a loopback address). `start()` binds and runs; `close()` stops.

    Kinematic state is read with `tcp_pose_at(t_monotonic)` / `tcp_poses_at(ts)` (host
    monotonic seconds, interpolated from a 500 Hz history), `q()` and `tcp_pose()`.
    `limits` (`ur_motion.SafetyLimits`) are the robot's safety configuration.
    """

    ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING
    SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP = SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP

    def __init__(self, host: str = "127.0.0.1", *, tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M,
                 start_q=None, rate_hz: float = 500.0, history_s: float = 120.0,
                 serial_number: str = "20215500042", pstop_unlock_delay_s: float = 0.0,
                 ports=(RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT), limits: SafetyLimits | None = None):
        if not host.startswith("127."):
            raise ValueError(f"the simulated controller binds loopback addresses only, got {host!r}")
        self.host = host
        self.ports = dict(zip(("rtde", "dashboard", "script"), ports))
        self.dt = 1.0 / rate_hz
        self.serial_number = serial_number
        self.pstop_unlock_delay_s = pstop_unlock_delay_s
        self.limits = limits or SafetyLimits()
        T_ft = kin.tcp_transform(tcp_offset_m)
        self.arm = ArmMotion(T_ft, kin.default_start_q(T_ft) if start_q is None else start_q, self.dt, self.limits)
        self.lock = self._lock = threading.RLock()
        self.history = PoseHistory(int(history_s * rate_hz))
        self.script = ScriptInterpreter(self)
        self.rtde = RTDEServer(self)
        # controller modes
        self.robot_mode = ROBOT_MODE_RUNNING
        self.safety_mode = SAFETY_NORMAL
        self.pstop_time = -math.inf
        self.fault_reason = ""
        self.program_loaded = ""
        # time and threads
        self._tick = 0
        self._t0_host = 0.0
        self.running = False
        self._silent = False
        self._listening = False
        self._listeners: dict[str, socket.socket] = {}
        self._other_socks: list[socket.socket] = []
        self._threads: list[threading.Thread] = []
        self._restore_timer: threading.Timer | None = None

    # ---------------------------------------------------------------- compatibility views
    @property
    def _pose(self) -> np.ndarray:
        return self.arm.pose

    @property
    def runtime_state(self) -> int:
        return self.script.runtime_state

    @property
    def commands_log(self) -> list:
        return self.script.commands_log

    # ---------------------------------------------------------------- lifecycle
    def start(self):
        self._t0_host = time.monotonic()
        self.history.offset = self._t0_host
        self._record(0.0)
        self.running = True
        self._open_listeners()
        t = threading.Thread(target=self._loop, name="ur-sim-loop", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def close(self):
        self.running = False
        if self._restore_timer is not None:
            self._restore_timer.cancel()
        self._close_listeners()
        self._close_clients()
        for t in self._threads:
            t.join(timeout=2.0)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()

    def _open_listeners(self):
        for name, port in self.ports.items():
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            # After drop_connections the old accepted sockets may still hold the port for a
            # moment (FIN_WAIT): retry briefly instead of failing the restore.
            deadline = time.monotonic() + 3.0
            while True:
                try:
                    s.bind((self.host, port))
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        s.close()
                        raise
                    time.sleep(0.05)
            s.listen(8)
            self._listeners[name] = s
            t = threading.Thread(target=self._accept_loop, args=(name, s), name=f"ur-sim-{name}", daemon=True)
            t.start()
        self._listening = True

    def _close_listeners(self):
        self._listening = False
        for s in self._listeners.values():
            try:
                s.close()
            except OSError:
                pass
        self._listeners.clear()

    def _close_clients(self):
        self.rtde.close_all()
        for s in list(self._other_socks):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            try:
                s.close()
            except OSError:
                pass
        self._other_socks.clear()

    def _accept_loop(self, name, lsock):
        handler = {"rtde": self.rtde.serve, "dashboard": self._serve_dashboard, "script": self._serve_script}[name]
        while self.running:
            try:
                r, _, _ = select.select([lsock], [], [], 0.2)
            except (OSError, ValueError):
                return
            if not r:
                continue
            try:
                sock, addr = lsock.accept()
            except OSError:
                return
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=handler, args=(sock, addr), name=f"ur-sim-{name}-client", daemon=True).start()

    # ---------------------------------------------------------------- kinematic state
    def t_controller(self) -> float:
        return self._tick * self.dt

    def q(self) -> np.ndarray:
        with self._lock:
            return self.arm.q.copy()

    def tcp_pose(self) -> np.ndarray:
        with self._lock:
            return self.arm.T.copy()

    def tcp_pose_at(self, t_monotonic: float) -> np.ndarray:
        """T_B_C at a host monotonic time (clamped to the recorded span)."""
        return self.history.poses_at(np.array([t_monotonic]))[0][0]

    def tcp_poses_at(self, t_monotonic):
        """(T_B_C (N,4,4), valid (N,)) at host monotonic times."""
        return self.history.poses_at(t_monotonic)

    @property
    def tcp_transform(self) -> np.ndarray:
        return self.arm.T_ft.copy()

    # ---------------------------------------------------------------- fault injection
    def trigger_protective_stop(self, reason: str = "injected protective stop"):
        with self._lock:
            self.protective_stop(reason)

    def trigger_emergency_stop(self, reason: str = "injected emergency stop"):
        with self._lock:
            self.safety_mode = SAFETY_ROBOT_EMERGENCY_STOP
            self.fault_reason = reason
            self.stop_motion(fast=True)
            self.script.end_program()
            self.robot_mode = ROBOT_MODE_POWER_OFF

    def drop_connections(self, mode: str = "close"):
        """'close': close every client socket and refuse new ones until `clear_faults()`;
        'silent': keep sockets open but stop streaming (a frozen controller)."""
        if mode == "silent":
            self._silent = True
            return
        if mode != "close":
            raise ValueError("mode must be 'close' or 'silent'")
        self._close_listeners()
        self._close_clients()

    def restart(self, down_s: float = 2.0):
        """A controller reboot: every connection drops, the arm stops where it is, the
        program and registers are gone, and after `down_s` the ports answer again with the
        robot powered off (it needs `power on` + `brake release`, as after a real boot)."""
        if not (0.0 <= down_s <= 600.0):
            raise ValueError("restart time must be within 0..600 s")
        with self._lock:
            self.arm.halt()
            self.script.end_program()
            self.script.reset_registers()
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self.safety_mode = SAFETY_NORMAL
            self.fault_reason = "controller restarted"
            self.program_loaded = ""
        self.drop_connections("close")
        self._restore_timer = threading.Timer(down_s, self._restore_after_restart)
        self._restore_timer.daemon = True
        self._restore_timer.start()

    def home(self, q=None):
        """Put the arm at `q` (default: the start posture) at once: a reset between test runs
        (a simulator's liberty; a real arm would have to move there)."""
        with self._lock:
            q = kin.default_start_q(self.arm.T_ft) if q is None else np.asarray(q, float)
            if q.shape != (6,) or not np.all(np.isfinite(q)) or not kin.within_joint_limits(q):
                raise ValueError("home needs six finite joint angles within the limits")
            self.arm.halt()
            self.arm.q = q.copy()
            self.arm.set_tcp(self.arm.T_ft)

    def _restore_after_restart(self):
        if self.running and not self._listening:
            self._open_listeners()

    def clear_faults(self, full: bool = False):
        """Release an e-stop button and restore connections. The robot then needs dashboard
        `power on` + `brake release`, and a protective stop needs `unlock protective stop`,
        as on the real robot. `full=True` also does those (a reset for the world process)."""
        with self._lock:
            if self.safety_mode in (6, SAFETY_ROBOT_EMERGENCY_STOP):
                self.safety_mode = SAFETY_NORMAL
            if full:
                self.safety_mode = SAFETY_NORMAL
                self.robot_mode = ROBOT_MODE_RUNNING
            self.fault_reason = ""
        self._silent = False
        if not self._listening and self.running:
            self._open_listeners()

    def status(self) -> dict:
        with self._lock:
            return {"t": self.t_controller(), "q": self.arm.q.tolist(), "tcp_pose": self.arm.pose.tolist(),
                    "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
                    "runtime_state": self.script.runtime_state, "moving": self.arm.motion is not None,
                    "fault_reason": self.fault_reason, "out_int": self.script.out_int[:3],
                    "tcp_speed": self.arm.tcp_speed.tolist(), "qd": self.arm.qd.tolist(),
                    "loop_alive": any(t.is_alive() for t in self._threads if t.name == "ur-sim-loop"),
                    "commands": [c for _, c in self.script.commands_log[-50:]]}

    # ---------------------------------------------------------------- modes and stops
    def can_run_program(self) -> bool:
        return self.safety_mode == SAFETY_NORMAL and self.robot_mode == ROBOT_MODE_RUNNING

    def stop_motion(self, fast: bool = False):
        m = self.arm.motion
        if m is None:
            return
        dec = PROTECTIVE_STOP_DEC_LINEAR if m.path.kind == "linear" else PROTECTIVE_STOP_DEC_JOINT
        self.arm.stop(self.t_controller(), dec * (ESTOP_DEC_FACTOR if fast else 1.0))

    def protective_stop(self, reason):
        self.safety_mode = SAFETY_PROTECTIVE_STOP
        self.fault_reason = reason
        self.pstop_time = time.monotonic()
        self.stop_motion()
        self.script.end_program()  # on a real robot the protective stop ends the control script

    def script_error(self, reason):
        """A runtime error in the program: the arm stops along its path, the program ends."""
        self.fault_reason = reason
        self.stop_motion()
        self.script.kill_async_move()
        self.script.end_program()

    def safety_status_bits(self) -> int:
        if self.safety_mode == SAFETY_NORMAL:
            return 1
        if self.safety_mode == SAFETY_PROTECTIVE_STOP:
            return 1 << 2
        if self.safety_mode in (6, SAFETY_ROBOT_EMERGENCY_STOP):
            return (1 << 6) | (1 << 7)
        return 1 << 9

    def robot_status_bits(self) -> int:
        bits = 0
        if self.robot_mode in (4, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING):
            bits |= 1
        if self.script.playing:
            bits |= 2
        return bits

    # ---------------------------------------------------------------- the control loop
    def _loop(self):
        next_t = self._t0_host + self.dt
        while self.running:
            now = time.monotonic()
            if now < next_t:
                time.sleep(next_t - now)
                continue
            # Fell behind (loaded machine): skip ticks so controller time keeps tracking
            # host time, as a real controller's clock would.
            ticks = max(1, int((now - self._t0_host) / self.dt) - self._tick)
            with self._lock:
                self._tick += ticks
                t = self._tick * self.dt
                try:
                    self._control_tick(t, ticks * self.dt)
                except Exception as exc:  # noqa: BLE001 - whatever a tick meets, the loop lives
                    self.arm.halt()
                    self.script.end_program()
                    self.fault_reason = f"controller error: {type(exc).__name__}: {exc}"
                self._record(t)
                payload_vals = state_values(self, t)
            next_t = self._t0_host + (self._tick + 1) * self.dt
            if not self._silent:
                self.rtde.stream(self._tick, payload_vals)

    def _control_tick(self, t, dt):
        quiet = self.script.watchdog_expired(time.monotonic())
        if quiet is not None:  # the client went silent: "stop" is the action ur_rtde asks for
            self.script_error(f"RTDE watchdog: no input from the client for {quiet:.2f} s")
        event, reason = self.arm.step(t, dt)
        if event == "violation":
            self.protective_stop(reason)
        if event:
            self.script.motion_finished()
        self.script.step(t)

    def _record(self, t):
        self.history.append(t, self.arm.pose)

    def now(self) -> float:
        return time.monotonic()

    def apply_inputs(self, names, vals):
        with self._lock:
            now = time.monotonic()
            for name, v in zip(names, vals):
                self.script.input_updated(name, now)
                if name.startswith("input_int_register_"):
                    self.script.in_int[int(name[19:])] = v
                elif name.startswith("input_double_register_"):
                    self.script.in_double[int(name[22:])] = v

    # ---------------------------------------------------------------- script and dashboard ports
    def _serve_script(self, sock, addr):
        self._other_socks.append(sock)
        sock.settimeout(0.5)
        try:
            while self.running:
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    continue
                if not data:
                    break
                with self._lock:
                    self.script.start_program()
        except OSError:
            pass
        finally:
            try:
                sock.close()
            except OSError:
                pass

    def _serve_dashboard(self, sock, addr):
        self._other_socks.append(sock)
        ur_dashboard.serve(self, sock)


# ---------------------------------------------------------------- separate process
class ControllerProcess:
    """Runs a SimulatedURController in a child process (needed by ur_rtde, see module doc) and
    forwards fault injection over its stdin. Use as a context manager."""

    def __init__(self, host: str = "127.0.0.1", *, startup_timeout_s: float = 15.0, extra_args=()):
        self.host = host
        self._timeout = startup_timeout_s
        self._args = list(extra_args)
        self._p: subprocess.Popen | None = None
        self._io_lock = threading.Lock()

    def start(self):
        env = dict(os.environ)
        self._p = subprocess.Popen(
            [sys.executable, "-m", "echogui.devices.sim.ur_controller", "--host", self.host, *self._args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, text=True, bufsize=1, env=env)
        line = self._readline(self._timeout)
        if not line.startswith("ready"):
            self.close()
            raise RuntimeError(f"simulated controller on {self.host} did not start: {line!r}")
        return self

    def _readline(self, timeout_s: float) -> str:
        r, _, _ = select.select([self._p.stdout], [], [], timeout_s)
        if not r:
            raise TimeoutError(f"simulated controller on {self.host} did not answer within {timeout_s} s")
        return self._p.stdout.readline().strip()

    def command(self, line: str, timeout_s: float = 5.0) -> str:
        with self._io_lock:
            self._p.stdin.write(line + "\n")
            self._p.stdin.flush()
            reply = self._readline(timeout_s)
        if reply.startswith("error"):
            raise RuntimeError(reply)
        return reply

    def trigger_protective_stop(self):
        self.command("pstop")

    def trigger_emergency_stop(self):
        self.command("estop")

    def drop_connections(self, mode: str = "close"):
        self.command(f"drop {mode}")

    def clear_faults(self, full: bool = False):
        self.command("clear full" if full else "clear")

    def restart(self, down_s: float = 2.0):
        self.command(f"restart {down_s}")

    def status(self) -> dict:
        return json.loads(self.command("status"))

    def tcp_pose(self) -> np.ndarray:
        return pose_vector_to_T(np.array(self.status()["tcp_pose"]))

    def close(self):
        if self._p is None:
            return
        try:
            if self._p.poll() is None:
                self._p.stdin.write("quit\n")
                self._p.stdin.flush()
                self._p.wait(timeout=3.0)
        except (OSError, subprocess.TimeoutExpired, ValueError):
            pass
        if self._p.poll() is None:
            self._p.kill()
            self._p.wait(timeout=3.0)
        for f in (self._p.stdin, self._p.stdout):
            try:
                f.close()
            except OSError:
                pass
        self._p = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Simulated UR5e controller (RTDE 30004, dashboard 29999, script 30003)")
    ap.add_argument("--host", default="127.0.0.1", help="loopback address to bind (127.x.y.z)")
    ap.add_argument("--tcp-offset", type=float, default=kin.DEFAULT_TCP_OFFSET_M, help="probe length along flange z, m")
    ap.add_argument("--workcell-limits", action="store_true",
                    help="the work cell's safety planes and tool-speed limit (default: UR's normal preset)")
    args = ap.parse_args(argv)
    limits = None
    if args.workcell_limits:
        from echogui.core.planning import DEFAULT_LAYOUT  # noqa: PLC0415
        limits = SafetyLimits.for_workcell(DEFAULT_LAYOUT)
    ctrl = SimulatedURController(args.host, tcp_offset_m=args.tcp_offset, limits=limits)
    try:
        ctrl.start()
    except OSError as exc:
        print(f"error cannot bind {args.host}: {exc}", flush=True)
        return 2
    print(f"ready {args.host}", flush=True)
    try:
        for line in sys.stdin:
            cmd = line.strip()
            try:
                if cmd == "pstop":
                    ctrl.trigger_protective_stop()
                elif cmd == "estop":
                    ctrl.trigger_emergency_stop()
                elif cmd.startswith("drop"):
                    ctrl.drop_connections(cmd.split()[1] if " " in cmd else "close")
                elif cmd.startswith("clear"):
                    ctrl.clear_faults(full=cmd.endswith("full"))
                elif cmd == "home":
                    ctrl.home()
                elif cmd.startswith("restart"):
                    ctrl.restart(float(cmd.split()[1]) if " " in cmd else 2.0)
                elif cmd == "status":
                    print(json.dumps(ctrl.status()), flush=True)
                    continue
                elif cmd == "quit":
                    print("ok", flush=True)
                    break
                else:
                    print(f"error unknown command {cmd!r}", flush=True)
                    continue
                print("ok", flush=True)
            except Exception as exc:  # report, keep serving
                print(f"error {exc}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        ctrl.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
