"""UR5e driver: commands through the real ur_rtde clients in a child process, state through
our own RTDE stream in this process (same code path for the simulated controller).

- Connect: the ur_rtde constructors hold the GIL while connecting and block without a
  deadline on a peer that accepts but never answers, so we first probe the three ports
  with plain sockets under our own timeout, then construct in a worker thread and wait for
  it with the same timeout (`RobotConnectionError` on failure; never a hang).
- State (default `state_stream="rtde"`): `rtde_stream.RTDEStateStream`, a second RTDE client
  on port 30004 that blocks in recv and decodes every 500 Hz package (none missed, no busy
  polling). It wakes once per `state_batch` = 10 packages (the kernel's SO_RCVLOWAT does the
  batching) and the block is ingested as array views of the received bytes: one lock, one
  `PoseHistory.extend`, a few numpy calls, whatever the block's length. Why: on a busy core
  each wake-up of a Python thread costs ~0.3 ms of cache-cold interpreter work, so the cost
  follows the wake-up rate, not the bytes (per-package wake-ups: ~3 % of a core). The price:
  `state()` is up to `state_batch` ticks (20 ms) older than it was; `wait_for_sample` (and
  so `wait()`, `stop()`) switches the stream to per-package wake-ups while it waits, so a
  state read "after an event" is not delayed by the batching. Fallback
  `state_stream="ur_rtde"`: a thread polls RTDEReceiveInterface at `poll_hz` (costs ~5× the
  CPU and misses samples when it runs late). Either way each new controller `timestamp`
  goes into a `PoseHistory` on the controller clock, mapped to host monotonic time by the
  running minimum of (host − robot) (a sample arrives after it was taken; the newest sample
  of a batch arrived just before the read, so the bound stays as tight as per package).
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
- Disconnect: flagged when the stream's socket closes or no new sample arrived for
  `stale_after_s` (ur_rtde getters keep returning old values after a disconnect), counted
  from when the newest sample was taken (host clock), so a batch read late cannot extend it.
- Motion: `execute` takes only an `ApprovedMotion` (re-verified, and it must start where the
  robot is), sends it asynchronously and `progress()` / `wait()` follow it; protective and
  emergency stops are read from safety_mode / safety_status_bits and raised as errors.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from echogui.core.geometry import pose_vector_to_T
from echogui.devices.robot.control_process import ControlClient
from echogui.devices.robot.errors import (EmergencyStop, MotionFailed, MotionRejected, ProtectiveStop,
                                          RobotConnectionError, RobotDisconnected, RobotError)
from echogui.devices.robot.rtde_stream import STATE_VARIABLES, RTDEStateStream
from echogui.devices.robot.state import (SAFETY_BIT_ESTOP, SAFETY_BIT_PROTECTIVE_STOP, SAFETY_BIT_ROBOT_ESTOP,
                                         SAFETY_BIT_SYSTEM_ESTOP, PoseHistory, RobotState, emergency_stopped_mask,
                                         protective_stopped_mask)
from echogui.devices.safety import ApprovedMotion, SafetyViolation, verify_approved

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003
_RECEIVE_VARIABLES = ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "actual_TCP_speed", "robot_mode",
                      "safety_mode", "runtime_state", "robot_status_bits", "safety_status_bits", "speed_scaling"]
# A motion must start where the robot is, or the approved path is not the executed path.
START_TOLERANCE_M = 0.002
START_TOLERANCE_RAD = 0.01
STATE_STREAMS = ("rtde", "ur_rtde")
_SAMPLE_PERIOD_S = 0.002  # 500 Hz
# ur_rtde's RTDE watchdog (setWatchdog / kickWatchdog): the controller stops the program,
# and with it the arm, when the app has not kicked it for 1/WATCHDOG_MIN_HZ s - a pulled
# cable, a dead command child, a hung app. Kicks come from this process (through the child),
# so all three count; 1 s rides out a loaded host's scheduling hiccups.
WATCHDOG_MIN_HZ = 1.0
WATCHDOG_KICK_S = 0.1
STOP_TIMEOUT_S = 3.0
_WAIT_POLL_S = 0.02  # a round trip to the command child costs ~0.3 ms of CPU there
# Any of these set (or safety mode ≠ NORMAL) sends a block through the detailed fault checks.
_STOP_BITS = (1 << SAFETY_BIT_PROTECTIVE_STOP | 1 << SAFETY_BIT_ESTOP | 1 << SAFETY_BIT_ROBOT_ESTOP
              | 1 << SAFETY_BIT_SYSTEM_ESTOP)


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


class URRobot:
    """`state_stream`: "rtde" (default, our blocking RTDE client, `state_batch` packages per
    wake-up) or "ur_rtde" (RTDEReceiveInterface polled at `poll_hz`, the fallback).
    `control_frequency_hz` and `control_timer_slack_s` tune RTDEControlInterface's own
    receive loop (see module doc)."""

    def __init__(self, host: str, connect_timeout_s: float = 5.0, *, stale_after_s: float = 0.4,
                 poll_hz: float = 500.0, history_s: float = 120.0, state_stream: str = "rtde",
                 state_batch: int = 10, control_frequency_hz: float = 125.0, control_timer_slack_s: float = 0.008):
        if state_stream not in STATE_STREAMS:
            raise ValueError(f"state_stream must be one of {STATE_STREAMS}, got {state_stream!r}")
        self.host = host
        self.connect_timeout_s = connect_timeout_s
        self.stale_after_s = stale_after_s
        self.poll_period = 1.0 / poll_hz
        self.state_stream = state_stream
        self.state_batch = max(1, int(state_batch))
        self.control_frequency_hz = control_frequency_hz
        self.control_timer_slack_s = control_timer_slack_s
        self.history = PoseHistory(int(history_s * 500))
        self._rtde_r = None
        self._control: ControlClient | None = None
        self._stream: RTDEStateStream | None = None
        self._poll_thread = None
        self._stop_poll = threading.Event()
        self._lock = threading.Lock()
        self._sample_event = threading.Condition(self._lock)
        self._sample_waiters = 0  # notify only when someone waits: ingest runs 500 times a second
        self._raw = None
        self._last_ts = None
        self._last_change_host = 0.0
        self._offset = np.inf
        self._connected = False
        self._fault: RobotError | None = None
        self._motion: ApprovedMotion | None = None
        self._motion_op_id = None
        self._motion_seen_running = False
        self._kicker: threading.Thread | None = None
        self._stop_kicks = threading.Event()
        self.samples_received = 0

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

    def _connect_receive(self, left_s: float, timeout_s: float):
        """RTDEReceiveInterface for the fallback stream, built in a worker thread (its
        constructor holds the GIL and has no deadline of its own)."""
        result: dict = {}

        def work():
            try:
                import rtde_receive  # noqa: PLC0415 - C++ module, imported where needed
                result["ok"] = rtde_receive.RTDEReceiveInterface(self.host, frequency=500.0,
                                                                 variables=_RECEIVE_VARIABLES)
            except Exception as exc:  # ur_rtde raises RuntimeError with its own text
                result["error"] = exc

        t = threading.Thread(target=work, name=f"ur-connect-{self.host}", daemon=True)
        t.start()
        t.join(left_s)
        if t.is_alive() or "error" in result:
            self._close_stream()
            why = f"ur_rtde did not connect within {timeout_s:.1f} s" if t.is_alive() else result["error"]
            raise RobotConnectionError(f"robot {self.host}: {why}")
        return result["ok"]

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

    def _reset_stream_state(self):
        with self._lock:
            self._raw = None
            self._last_ts = None
            self._offset = np.inf
            self._fault = None

    def _close_stream(self):
        stream, self._stream = self._stream, None
        if stream is not None:
            stream.close()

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

    def is_connected(self) -> bool:
        age = time.monotonic() - self._last_change_host
        if self._connected and age > self.stale_after_s:
            self._mark_disconnected(f"no new state for {age * 1000:.0f} ms")
            return False
        return self._connected and not isinstance(self._fault, RobotDisconnected)

    def _mark_disconnected(self, why: str):
        with self._lock:
            first = not isinstance(self._fault, RobotDisconnected)
            if first:
                self._fault = RobotDisconnected(f"robot {self.host}: state stream lost ({why})")
            if self._sample_waiters:
                self._sample_event.notify_all()
        control = self._control
        if first and control is not None:
            # We cannot see the robot: its command child goes too. A call blocked in ur_rtde
            # on the dead connection returns at once, the kicks stop, and the controller's
            # watchdog stops the program (a robot we cannot see must not move). A reconnect
            # starts a new child.
            control.abandon()

    # ---------------------------------------------------------------- state stream
    def _ingest(self, ts: np.ndarray, poses: np.ndarray, safety_mode: np.ndarray, sbits: np.ndarray, raw,
                now: float) -> None:
        """A block of controller samples in order (either stream; K ≥ 1 rows, any numeric
        dtype, e.g. big-endian views of the wire bytes): history, clock offset, faults.
        Samples whose timestamp is not newer are dropped (a repeated timestamp is no sign of
        life); `raw` is the newest sample, for `state()`. The common case (timestamps
        increasing, safety normal) is a handful of numpy calls per block, whatever its length."""
        last = self._last_ts
        if last is not None and ts[0] < last - 1.0:  # controller restarted: its clock began again
            self.history.clear()
            self._last_ts = last = None
            self._offset = np.inf
        kept = self.history.extend(ts, poses)  # drops what is not newer, as below
        if kept < len(ts):  # repeated or out-of-order timestamps, or a restart inside the block
            ts = np.asarray(ts, dtype=float)
            prev = np.concatenate(([-np.inf if last is None else last], ts[:-1]))
            restart = np.flatnonzero(ts < prev - 1.0)
            if restart.size:  # rare: account for the samples before it, then start afresh
                r = int(restart[0])
                for part, part_raw in ((slice(0, r), None), (slice(r, None), raw)):
                    self.history.clear()
                    self._last_ts = None
                    self._offset = np.inf
                    self._ingest(ts[part], poses[part], safety_mode[part], sbits[part], part_raw, now)
                return
            keep = ts > np.maximum.accumulate(prev)
            if not keep.any():
                return
            ts, safety_mode, sbits = ts[keep], np.asarray(safety_mode)[keep], np.asarray(sbits)[keep]
        ts_new = float(ts[-1])
        offset = min(self._offset, now - ts_new)
        self._offset = offset
        self.history.offset = offset
        self._last_ts = ts_new
        # Staleness counts from when the newest sample was taken (host clock), not from when
        # a batch was read: a batch the reader picked up late must not extend the deadline.
        self._last_change_host = ts_new + offset
        estop = pstop = False
        if (safety_mode != 1).any() or (sbits & _STOP_BITS).any():
            estop = bool(emergency_stopped_mask(safety_mode, sbits).any())
            pstop = not estop and bool(protective_stopped_mask(safety_mode, sbits).any())
        with self._lock:
            self.samples_received += len(ts)
            if raw is not None:
                self._raw = raw
            if estop:
                if not isinstance(self._fault, EmergencyStop):
                    sm = int(np.asarray(safety_mode)[emergency_stopped_mask(safety_mode, sbits)][0])
                    self._fault = EmergencyStop(f"robot {self.host}: emergency stop (safety mode {sm})")
            elif pstop:
                if not isinstance(self._fault, (ProtectiveStop, EmergencyStop)):
                    self._fault = ProtectiveStop(f"robot {self.host}: protective stop")
            if self._sample_waiters:
                self._sample_event.notify_all()

    def _on_rtde_block(self, block, t_recv: float) -> None:
        # Strided views of the received bytes (no copies, no per-sample Python); the state
        # tuple is decoded in state(), for the one sample somebody reads.
        self._ingest(block.column("timestamp"), block.column("actual_TCP_pose"), block.column("safety_mode"),
                     block.column("safety_status_bits"), block, t_recv)

    def _poll(self):
        """Fallback stream: poll RTDEReceiveInterface (it only keeps the newest sample)."""
        r = self._rtde_r
        period = self.poll_period
        next_t = time.monotonic()
        while not self._stop_poll.is_set():
            try:
                ts = r.getTimestamp()
                alive = r.isConnected()
            except Exception:
                alive, ts = False, self._last_ts
            # Read the clock after the sample: host − robot must never come out smaller than
            # the true offset (a preemption before the read would otherwise lower the minimum).
            now = time.monotonic()
            if ts != self._last_ts and alive:
                pose = r.getActualTCPPose()
                safety_mode = r.getSafetyMode()
                sbits = r.getSafetyStatusBits()
                self._ingest(np.array([ts]), np.array([pose]), np.array([safety_mode]), np.array([sbits]),
                             (ts, pose, safety_mode, sbits), now)
            elif self._connected and (not alive or now - self._last_change_host > self.stale_after_s):
                age = now - self._last_change_host
                self._mark_disconnected(f"{'socket closed' if not alive else 'no new state'} for {age * 1000:.0f} ms")
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -0.05:
                next_t = time.monotonic()
            elif delay > 0:
                time.sleep(delay)

    def wait_for_sample(self, t_host: float, timeout_s: float = 1.0) -> bool:
        """Block until a sample taken at or after host time `t_host` has arrived (True), or
        `timeout_s` passes (False). Use it to read the state after an event, e.g. a stop.
        While anybody waits, the stream wakes per package, so batching adds no delay here."""
        stream = self._stream
        with self._lock:
            if self._last_ts is not None and self._last_ts + self._offset >= t_host:
                return True
            self._sample_waiters += 1
            if stream is not None and self._sample_waiters == 1:
                stream.set_batch(1)
            try:
                return self._sample_event.wait_for(
                    lambda: self._last_ts is not None and self._last_ts + self._offset >= t_host, timeout_s)
            finally:
                self._sample_waiters -= 1
                if stream is not None and self._sample_waiters == 0:
                    stream.set_batch(self.state_batch)

    def state(self) -> RobotState:
        with self._lock:
            raw = self._raw
            offset = self._offset
        if raw is None or not self._connected:
            raise RobotDisconnected(f"robot {self.host}: not connected")
        if self.state_stream == "rtde":
            f = raw.fields  # raw: the last PackageBlock; its newest package is the state
            v = raw.values(-1)
            st = RobotState(t_host=v[f["timestamp"]] + offset,
                            T_B_C=pose_vector_to_T(np.array(v[f["actual_TCP_pose"]])),
                            q=np.array(v[f["actual_q"]]), robot_mode=v[f["robot_mode"]],
                            safety_mode=v[f["safety_mode"]], runtime_state=v[f["runtime_state"]],
                            t_robot=v[f["timestamp"]], qd=np.array(v[f["actual_qd"]]),
                            tcp_speed=np.array(v[f["actual_TCP_speed"]]),
                            robot_status_bits=v[f["robot_status_bits"]],
                            safety_status_bits=v[f["safety_status_bits"]], speed_scaling=v[f["speed_scaling"]])
        else:
            r = self._rtde_r
            if r is None:
                raise RobotDisconnected(f"robot {self.host}: not connected")
            ts, pose, safety_mode, sbits = raw
            st = RobotState(t_host=ts + offset, T_B_C=pose_vector_to_T(np.array(pose)),
                            q=np.array(r.getActualQ()), robot_mode=r.getRobotMode(), safety_mode=safety_mode,
                            runtime_state=r.getRuntimeState(), t_robot=ts, qd=np.array(r.getActualQd()),
                            tcp_speed=np.array(r.getActualTCPSpeed()), robot_status_bits=r.getRobotStatus(),
                            safety_status_bits=sbits, speed_scaling=r.getSpeedScaling())
        if not self.is_connected():
            return RobotState(**{**st.__dict__, "connected": False})
        return st

    def fault(self) -> RobotError | None:
        """The active fault (ProtectiveStop, EmergencyStop, RobotDisconnected) or None."""
        self.is_connected()  # staleness is a fault even between two polls
        with self._lock:
            return self._fault

    def _raise_fault(self):
        f = self.fault()
        if f is not None:
            raise f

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

    def _sync_state(self):
        """The control and state streams are separate connections: after the control side
        reports an event (motion done, stopped), wait for a state sample taken after it so
        `state()` shows the robot as it is now. By controller time, not by counting
        samples: under load the samples next in the socket can be older than the event.
        One tick of margin covers the host-time mapping's ≤ one-way-latency overestimate;
        the timeout only matters when the stream is dead (then state() says so anyway)."""
        self.wait_for_sample(time.monotonic() + _SAMPLE_PERIOD_S, timeout_s=1.0)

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
        with self._lock:
            self._fault = None
        self._motion = None
        self._call("reuploadScript", timeout_s=timeout_s + 5.0)
        self._wait_for_script(timeout_s)
        self._arm_watchdog()

    def recover_emergency_stop(self, timeout_s: float = 10.0) -> None:
        """After the e-stop button is released: power on, brake release, re-upload the script."""
        # Returns at once when released; the timeout only bounds how long a state sample
        # taken after the release may take to arrive on a loaded host.
        self._wait_for(lambda s: not s.emergency_stopped, 2.0, "emergency stop to be released")
        self._call("powerOn", target="dashboard")
        self._call("brakeRelease", target="dashboard")
        self._wait_for(lambda s: s.robot_mode == 7, timeout_s, "robot to be RUNNING")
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
