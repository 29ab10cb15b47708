"""UR5e driver: commands through the real ur_rtde clients in a child process, state through
our own RTDE stream in this process (same code path for the simulated controller).

- Connect: the ur_rtde constructors hold the GIL while connecting and block without a
  deadline on a peer that accepts but never answers, so we first probe the three ports
  with plain sockets under our own timeout, then construct in a worker thread and wait for
  it with the same timeout (`RobotConnectionError` on failure; never a hang).
- State: `ur_state.URStateReader`, which this class extends: our own RTDE stream (or the
  ur_rtde fallback), every sample in a `PoseHistory` on the host clock, the disconnect and
  the stops it shows.
- Commands: RTDEControlInterface and DashboardClient live in a child process
  (`control_process`), reached over a JSON-lines channel: ur_rtde's control client can
  abort its whole process (its reconnect thread meeting a reset peer), and there that is a
  robot fault — RobotDisconnected naming how the child ended — not the end of the app and
  its session. When the child ends unasked, the driver also sends the dashboard `stop` on a
  plain socket of its own, so a motion in flight halts (the program stops) even though
  the client that started it is gone. A command round trip costs ~0.3 ms of CPU in the
  child (a cache-cold interpreter wake-up), so `wait()` asks for the motion's progress
  word every 20 ms: the end of a motion is seen up to 20 ms later than in-process, faults
  at once (they come from the state stream). Measured during a 10 s moveL on the loaded
  2-core host: app 1.7 % + child 2.0 % of a core (in-process at 4 ms polls: 3.2 %); idle
  with the state stream: 2.25 % together (benchmarks/robot_stream.py).
- Watchdog: after connecting (and after every recovery) the driver asks ur_rtde's script
  for the controller's RTDE watchdog and kicks it at 10 Hz from a thread of this process:
  when the kicks stop for 1 s (cable pulled, command child dead, this process hung) the
  controller stops the program and the arm with it. STOP on a lost connection returns at
  once with RobotDisconnected (the watchdog is what can still halt the arm then).
- Command side CPU: RTDEControlInterface's receive thread polls (`available()`, then
  `sleep_for(100 µs)`; only after 21 empty polls does it block in a read). It only has to
  see the command hand-shake registers, runtime state and safety bits, so it subscribes at
  `control_frequency_hz` = 125 Hz, not 500, and is created under a Linux timer slack of
  `control_timer_slack_s` = 8 ms (prctl PR_SET_TIMERSLACK, inherited by the threads the
  constructor starts): the kernel coalesces its sleeps into ~1/slack wake-ups a second,
  about one per package. Its state lags by up to period + slack (~16 ms), which only
  lengthens each command hand-shake (getForwardKinematics round trip ~16–20 ms instead of
  ~5–8) and the moment `wait()` sees a motion end; safety state and poses come from our
  stream. Measured with benchmarks/robot_stream.py (4 runs, loaded 2-core host): whole app
  process 2.0–2.5 % of a core with these defaults (our reader 1.4–1.6 %, the rest ≈ 0.6–0.8 %),
  2.8–3.4 % with batching but the former 500 Hz / 2 ms control client, 5.0–5.3 % for the
  former per-package reader with it.
- Motion: `execute` takes only an `ApprovedMotion` (re-verified, and it must start where the
  robot is), sends it asynchronously and `progress()` / `wait()` follow it; protective and
  emergency stops (latched by the state reader) are raised as errors.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from echogui.devices.robot.control_process import ControlClient
from echogui.devices.robot.errors import (EmergencyStop, MotionFailed, MotionRejected, ProtectiveStop,
                                          RobotConnectionError, RobotDisconnected, RobotError)
from echogui.devices.robot.rtde_stream import STATE_VARIABLES, RTDEStateStream
from echogui.devices.robot.ur_state import URStateReader
from echogui.devices.safety import ApprovedMotion, SafetyViolation, verify_approved

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003
# A motion must start where the robot is, or the approved path is not the executed path.
START_TOLERANCE_M = 0.002
START_TOLERANCE_RAD = 0.01
# ur_rtde's RTDE watchdog (setWatchdog / kickWatchdog): the controller stops the program,
# and with it the arm, when the app has not kicked it for 1/WATCHDOG_MIN_HZ s - a pulled
# cable, a dead command child, a hung app. Kicks come from this process (through the child),
# so all three count; 1 s rides out a loaded host's scheduling hiccups.
WATCHDOG_MIN_HZ = 1.0
WATCHDOG_KICK_S = 0.1
STOP_TIMEOUT_S = 3.0
_WAIT_POLL_S = 0.02  # a round trip to the command child costs ~0.3 ms of CPU there


def _dashboard_stop(host: str, timeout_s: float = 1.0) -> bool:
    """Dashboard `stop` over a plain socket: halts the running program (and so the motion)
    when the client that commanded it is gone. True if the controller answered."""
    try:
        with socket.create_connection((host, DASHBOARD_PORT), timeout=timeout_s) as s:
            s.settimeout(timeout_s)
            s.recv(256)  # the welcome line
            s.sendall(b"stop\n")
            return bool(s.recv(256))
    except OSError:
        return False


def _probe(host: str, timeout_s: float) -> None:
    """Fail fast (no ur_rtde call) when the controller is not there or does not answer."""
    deadline = time.monotonic() + timeout_s
    for port in (RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT):
        left = deadline - time.monotonic()
        if left <= 0:
            raise RobotConnectionError(f"robot {host}: connection timed out after {timeout_s:.1f} s")
        try:
            with socket.create_connection((host, port), timeout=left) as s:
                s.settimeout(max(deadline - time.monotonic(), 0.01))
                if port == RTDE_PORT:  # RTDE protocol version request, as ur_rtde sends it
                    s.sendall(b"\x00\x05V\x00\x02")
                    if len(s.recv(4)) < 4:
                        raise RobotConnectionError(f"robot {host}: RTDE port closed during handshake")
                elif port == DASHBOARD_PORT:
                    if not s.recv(256):
                        raise RobotConnectionError(f"robot {host}: dashboard server closed the connection")
        except socket.timeout:
            raise RobotConnectionError(f"robot {host}: no answer on port {port} within {timeout_s:.1f} s") from None
        except OSError as exc:
            raise RobotConnectionError(f"robot {host}: cannot connect to port {port} ({exc.strerror or exc})") from None


class URRobot(URStateReader):
    """`state_stream`: "rtde" (default, our blocking RTDE client, `state_batch` packages per
    wake-up) or "ur_rtde" (RTDEReceiveInterface polled at `poll_hz`, the fallback).
    `control_frequency_hz` and `control_timer_slack_s` tune RTDEControlInterface's own
    receive loop (see module doc)."""

    def __init__(self, host: str, connect_timeout_s: float = 5.0, *, stale_after_s: float = 0.4,
                 poll_hz: float = 500.0, history_s: float = 120.0, state_stream: str = "rtde",
                 state_batch: int = 10, control_frequency_hz: float = 125.0, control_timer_slack_s: float = 0.008):
        super().__init__(host, stale_after_s=stale_after_s, poll_hz=poll_hz, history_s=history_s,
                         state_stream=state_stream, state_batch=state_batch)
        self.connect_timeout_s = connect_timeout_s
        self.control_frequency_hz = control_frequency_hz
        self.control_timer_slack_s = control_timer_slack_s
        self._control: ControlClient | None = None
        self._motion: ApprovedMotion | None = None
        self._motion_op_id = None
        self._motion_seen_running = False
        self._kicker: threading.Thread | None = None
        self._stop_kicks = threading.Event()

    # ---------------------------------------------------------------- connection
    def connect(self, timeout_s: float | None = None) -> None:
        timeout_s = self.connect_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        _probe(self.host, timeout_s)
        self._reset_stream_state()
        if self.state_stream == "rtde":
            # Plain sockets under our own deadline (no GIL held): safe in the calling thread.
            stream = RTDEStateStream(self.host, STATE_VARIABLES, frequency_hz=500.0, on_samples=self._on_rtde_block,
                                     on_lost=self._mark_disconnected, stale_after_s=self.stale_after_s,
                                     batch=self.state_batch)
            stream.connect(max(deadline - time.monotonic(), 0.05))
            self._stream = stream
        want_receive = self.state_stream == "ur_rtde"
        r = None
        if want_receive:  # the fallback receive client stays in this process (it polls at 500 Hz)
            r = self._connect_receive(max(deadline - time.monotonic(), 0.05), timeout_s)
        control = ControlClient(self.host, self.control_frequency_hz, self.control_timer_slack_s,
                                on_exit=self._on_control_exit)
        try:
            control.start(max(deadline - time.monotonic(), 0.5))
        except RobotConnectionError:
            self._close_stream()
            if r is not None:
                threading.Thread(target=r.disconnect, daemon=True).start()
            raise
        self._rtde_r, self._control = r, control
        self._connected = True  # faults were reset before the stream started; keep what it saw since
        self._last_change_host = time.monotonic()
        if want_receive:
            self._stop_poll.clear()
            self._poll_thread = threading.Thread(target=self._poll, name=f"ur-state-{self.host}", daemon=True)
            self._poll_thread.start()
        with self._lock:
            self._sample_waiters += 1
            self._sample_event.wait_for(lambda: self._raw is not None, max(deadline - time.monotonic(), 0.5))
            self._sample_waiters -= 1
            got = self._raw is not None
        if not got:
            self.disconnect()
            raise RobotConnectionError(f"robot {self.host}: no state received")
        self._arm_watchdog()
        self._stop_kicks.clear()
        self._kicker = threading.Thread(target=self._kick, name=f"ur-watchdog-{self.host}", daemon=True)
        self._kicker.start()

    def _arm_watchdog(self) -> None:
        """Ask the control script for the RTDE watchdog (it goes when the program stops)."""
        try:
            self._call("setWatchdog", WATCHDOG_MIN_HZ, timeout_s=5.0)
        except RobotDisconnected:
            raise
        except RobotError:
            pass  # not running yet (a protective stop): armed again by the recovery

    def _kick(self) -> None:
        while not self._stop_kicks.wait(WATCHDOG_KICK_S):
            c = self._control
            if c is None or not c.alive():
                return
            try:
                if self.state().runtime_state == 2:
                    c.call("control", "kickWatchdog", timeout_s=2.0)
            except RobotDisconnected:
                return
            except RobotError:
                pass  # between states; the next kick comes 0.1 s later

    def _on_control_exit(self, description: str) -> None:
        """The command child ended without being asked (watcher thread)."""
        with self._lock:
            if not isinstance(self._fault, RobotDisconnected):
                self._fault = RobotDisconnected(f"robot {self.host}: {description}")
            if self._sample_waiters:
                self._sample_event.notify_all()
        if self._motion is not None:
            _dashboard_stop(self.host)

    def _call(self, method: str, *args, target: str = "control", timeout_s: float = 10.0, **kwargs):
        c = self._control
        if c is None:
            raise RobotDisconnected(f"robot {self.host}: not connected")
        return c.call(target, method, *args, timeout_s=timeout_s, **kwargs)

    def disconnect(self) -> None:
        self._stop_kicks.set()
        if self._kicker is not None:
            self._kicker.join(timeout=3.0)
            self._kicker = None
        self._stop_poll.set()
        if self._poll_thread is not None:
            self._poll_thread.join(timeout=2.0)
            self._poll_thread = None
        self._close_stream()
        control, receive = self._control, self._rtde_r
        healthy = self._connected and not isinstance(self.fault(), RobotDisconnected)
        self._control = self._rtde_r = None
        self._connected = False
        if control is not None:
            if healthy and control.alive():
                try:
                    if control.call("control", "isConnected", timeout_s=2.0):
                        control.call("control", "stopScript", timeout_s=2.0)
                except RobotError:
                    pass  # already gone; nothing useful to report on teardown
            control.close()
        if receive is not None:
            # ur_rtde's own reconnect thread can block its disconnect() (it waits for a
            # first state without a deadline): a daemon thread with a timeout.
            t = threading.Thread(target=receive.disconnect, name=f"ur-close-{self.host}", daemon=True)
            t.start()
            t.join(timeout=3.0)

    def _mark_disconnected(self, why: str) -> bool:
        first = super()._mark_disconnected(why)
        control = self._control
        if first and control is not None:
            # We cannot see the robot: its command child goes too. A call blocked in ur_rtde
            # on the dead connection returns at once, the kicks stop, and the controller's
            # watchdog stops the program (a robot we cannot see must not move). A reconnect
            # starts a new child.
            control.abandon()
        return first

    # ---------------------------------------------------------------- motion
    def execute(self, motion: ApprovedMotion) -> None:
        """Start an approved motion asynchronously. Raises MotionRejected for anything that is
        not an intact ApprovedMotion or does not start at the robot's current pose."""
        try:
            verify_approved(motion)
        except SafetyViolation as exc:
            raise MotionRejected(str(exc)) from None
        if self._control is None:
            raise RobotDisconnected(f"robot {self.host}: not connected")
        self._raise_fault()
        st = self.state()
        if motion.kind == "linear":
            dp = np.linalg.norm(st.T_B_C[:3, 3] - motion.T_from[:3, 3])
            if dp > START_TOLERANCE_M:
                raise MotionRejected(f"approved path starts {dp * 1000:.1f} mm from the robot's current pose")
        else:
            dq = float(np.max(np.abs(st.q - motion.q_from)))
            if dq > START_TOLERANCE_RAD:
                raise MotionRejected(f"approved joint path starts {np.degrees(dq):.2f} deg from the current joints")
        op_before = self._call("async_status")[1]
        with self._lock:  # a child that dies from here on is a fault of this motion
            self._motion = motion
        if motion.kind == "linear":
            from echogui.core.geometry import T_to_pose_vector  # noqa: PLC0415
            ok = self._call("moveL", T_to_pose_vector(motion.T_to).tolist(), motion.speed, motion.acc,
                            asynchronous=True)
        else:
            ok = self._call("moveJ", motion.q_to.tolist(), motion.speed, motion.acc, asynchronous=True)
        if not ok:
            self._motion = None
            self._sync_state()  # a refusal because of a stop: report the stop
            self._raise_fault()
            raise MotionFailed(f"robot {self.host}: controller refused the motion")
        with self._lock:
            self._motion = motion
            self._motion_op_id = op_before
            self._motion_seen_running = True

    def _async_running(self) -> bool:
        return bool(self._call("async_status")[0])

    def progress(self) -> float:
        """Fraction of the current motion done (0..1), from the measured pose along the
        approved path (the controller's own progress word says only running/finished)."""
        m = self._motion
        if m is None:
            return 1.0
        st = self.state()
        if m.kind == "linear":
            d = m.T_to[:3, 3] - m.T_from[:3, 3]
            L2 = float(d @ d)
            if L2 < 1e-12:
                return 1.0 if not self._async_running() else 0.0
            return float(np.clip((st.T_B_C[:3, 3] - m.T_from[:3, 3]) @ d / L2, 0.0, 1.0))
        dq = m.q_to - m.q_from
        L2 = float(dq @ dq)
        if L2 < 1e-12:
            return 1.0
        return float(np.clip((st.q - m.q_from) @ dq / L2, 0.0, 1.0))

    def is_moving(self) -> bool:
        return self._motion is not None and self._async_running()

    def wait(self, timeout_s: float) -> bool:
        """Wait for the current motion. True when finished, False on timeout; raises
        ProtectiveStop / EmergencyStop / RobotDisconnected if one happens."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._raise_fault()
            if self._motion is None or not self._async_running():
                self._motion = None
                self._sync_state()
                # The control connection can see a motion end (aborted by a stop) before the
                # state stream shows why; the sample after it does.
                self._raise_fault()
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(_WAIT_POLL_S)

    def stop(self, deceleration: float | None = None) -> None:
        """Stop the current motion along its path (stopL for linear, stopJ for joint)."""
        if self._control is None:
            return
        m = self._motion
        f = self.fault()
        if isinstance(f, RobotDisconnected):
            # Nothing reaches the robot through a lost connection: try the dashboard, and the
            # controller's watchdog stops the program once the kicks stop arriving.
            _dashboard_stop(self.host, timeout_s=0.5)
            self._motion = None
            raise f
        try:
            if m is not None and m.kind == "joint":
                self._call("stopJ", a=deceleration or 2.0, asynchronous=False, timeout_s=STOP_TIMEOUT_S)
            else:
                self._call("stopL", a=deceleration or 10.0, asynchronous=False, timeout_s=STOP_TIMEOUT_S)
        except RobotDisconnected:
            # The command child is gone: stop the program, which halts the arm, another way.
            _dashboard_stop(self.host)
            self._motion = None
            raise
        self._motion = None
        self._sync_state()

    # ---------------------------------------------------------------- recovery
    def recover_protective_stop(self, timeout_s: float = 5.0) -> None:
        """Dashboard `unlock protective stop`, close the popup, re-upload the control script
        and wait until it runs again."""
        if self._control is None:
            raise RobotDisconnected(f"robot {self.host}: not connected")
        f = self.fault()
        if isinstance(f, (EmergencyStop, RobotDisconnected)):
            raise f
        try:
            self._call("closeSafetyPopup", target="dashboard")
            self._call("unlockProtectiveStop", target="dashboard")
        except RobotDisconnected:
            raise
        except RobotError as exc:
            raise ProtectiveStop(f"robot {self.host}: unlock refused: {exc}") from None
        self._wait_for(lambda s: not s.protective_stopped, timeout_s, "protective stop to clear")
        self._restart_script(timeout_s)

    def recover_emergency_stop(self, timeout_s: float = 10.0) -> None:
        """After the e-stop button is released: power on, brake release, re-upload the script."""
        # Returns at once when released; the timeout only bounds how long a state sample
        # taken after the release may take to arrive on a loaded host.
        self._wait_for(lambda s: not s.emergency_stopped, 2.0, "emergency stop to be released")
        self._call("powerOn", target="dashboard")
        self._call("brakeRelease", target="dashboard")
        self._wait_for(lambda s: s.robot_mode == 7, timeout_s, "robot to be RUNNING")
        self._restart_script(timeout_s)

    def _restart_script(self, timeout_s: float) -> None:
        """After a stop has cleared: the fault forgotten, the control script uploaded again and
        running, its watchdog armed."""
        with self._lock:
            self._fault = None
        self._motion = None
        self._call("reuploadScript", timeout_s=timeout_s + 5.0)
        self._wait_for_script(timeout_s)
        self._arm_watchdog()

    def _wait_for_script(self, timeout_s):
        """Both views must see the script running: RTDEControlInterface refuses every command
        while its own (separate, possibly lagging) state still says STOPPED."""
        self._wait_for(lambda s: s.runtime_state == 2 and self._call("isProgramRunning"), timeout_s,
                       "control script to run")

    def _wait_for(self, pred, timeout_s, what):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.state()
            if pred(st):
                return st
            time.sleep(0.005)
        raise RobotError(f"robot {self.host}: timed out waiting for {what}")

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc):
        self.disconnect()
