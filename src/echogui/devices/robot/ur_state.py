"""The state side of the UR5e driver (`devices.robot.ur.URRobot` adds the commands): the
controller's samples as they arrive, on the host clock, and the faults they show.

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
- Disconnect: flagged when the stream's socket closes or no new sample arrived for
  `stale_after_s` (ur_rtde getters keep returning old values after a disconnect), counted
  from when the newest sample was taken (host clock), so a batch read late cannot extend it.
- Faults: protective and emergency stops are read from safety_mode / safety_status_bits and
  latched (`fault()`), until a recovery clears them.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from echogui.core.geometry import pose_vector_to_T
from echogui.devices.robot.errors import (EmergencyStop, ProtectiveStop, RobotConnectionError, RobotDisconnected,
                                          RobotError)
from echogui.devices.robot.rtde_stream import RTDEStateStream
from echogui.devices.robot.state import (SAFETY_BIT_ESTOP, SAFETY_BIT_PROTECTIVE_STOP, SAFETY_BIT_ROBOT_ESTOP,
                                         SAFETY_BIT_SYSTEM_ESTOP, PoseHistory, RobotState, emergency_stopped_mask,
                                         protective_stopped_mask)

_RECEIVE_VARIABLES = ["timestamp", "actual_q", "actual_qd", "actual_TCP_pose", "actual_TCP_speed", "robot_mode",
                      "safety_mode", "runtime_state", "robot_status_bits", "safety_status_bits", "speed_scaling"]
STATE_STREAMS = ("rtde", "ur_rtde")
_SAMPLE_PERIOD_S = 0.002  # 500 Hz
# Any of these set (or safety mode ≠ NORMAL) sends a block through the detailed fault checks.
_STOP_BITS = (1 << SAFETY_BIT_PROTECTIVE_STOP | 1 << SAFETY_BIT_ESTOP | 1 << SAFETY_BIT_ROBOT_ESTOP
              | 1 << SAFETY_BIT_SYSTEM_ESTOP)


class URStateReader:
    """The robot's state from its stream: `history` (every sample's TCP pose on the host
    clock), `state()`, `wait_for_sample`, `fault()`, `is_connected()`. `state_stream`:
    "rtde" (our blocking RTDE client, `state_batch` packages per wake-up) or "ur_rtde"
    (RTDEReceiveInterface polled at `poll_hz`). The subclass connects the stream (`_stream`,
    or `_rtde_r` and the `_poll` thread) and sets `_connected`; `_lock` guards what the
    stream writes (and what the subclass shares with its threads)."""

    def __init__(self, host: str, *, stale_after_s: float = 0.4, poll_hz: float = 500.0, history_s: float = 120.0,
                 state_stream: str = "rtde", state_batch: int = 10):
        if state_stream not in STATE_STREAMS:
            raise ValueError(f"state_stream must be one of {STATE_STREAMS}, got {state_stream!r}")
        self.host = host
        self.stale_after_s = stale_after_s
        self.poll_period = 1.0 / poll_hz
        self.state_stream = state_stream
        self.state_batch = max(1, int(state_batch))
        self.history = PoseHistory(int(history_s * 500))
        self._rtde_r = None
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
        self.samples_received = 0

    # ---------------------------------------------------------------- connection
    def is_connected(self) -> bool:
        age = time.monotonic() - self._last_change_host
        if self._connected and age > self.stale_after_s:
            self._mark_disconnected(f"no new state for {age * 1000:.0f} ms")
            return False
        return self._connected and not isinstance(self._fault, RobotDisconnected)

    def _mark_disconnected(self, why: str) -> bool:
        """Latch RobotDisconnected (the stream's `on_lost`, or staleness); True the first time."""
        with self._lock:
            first = not isinstance(self._fault, RobotDisconnected)
            if first:
                self._fault = RobotDisconnected(f"robot {self.host}: state stream lost ({why})")
            if self._sample_waiters:
                self._sample_event.notify_all()
        return first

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

    def _sync_state(self):
        """The control and state streams are separate connections: after the control side
        reports an event (motion done, stopped), wait for a state sample taken after it so
        `state()` shows the robot as it is now. By controller time, not by counting
        samples: under load the samples next in the socket can be older than the event.
        One tick of margin covers the host-time mapping's ≤ one-way-latency overestimate;
        the timeout only matters when the stream is dead (then state() says so anyway)."""
        self.wait_for_sample(time.monotonic() + _SAMPLE_PERIOD_S, timeout_s=1.0)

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
