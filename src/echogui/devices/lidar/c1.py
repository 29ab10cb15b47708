"""Driver for the Slamtec RPLIDAR C1 on pyserial.

Requests (info, health, sample rate, configuration, reset) run in the caller's thread while not
scanning. `start_scan()` hands the port to a reader thread that decodes the stream (standard nodes
with `protocol.NodeDecoder`, dense capsules with `protocol.CapsuleDecoder`: both vectorised and
resynchronising; standard nodes then pass `plausibility.SampleCheck`, which drops the range spikes,
angle jumps and false revolution starts that the node format's check bits cannot see),
timestamps every sample on the host's
`time.monotonic()` clock and queues `SampleBlock`s; `read(timeout_s)` takes them. Failures in the
thread (port gone, stream stopped) are raised by the next `read()` and shown in `stats()`.

Timestamps: the device emits one sample per sample period, so sample k of a scan was measured at
`epoch + k * period - latency`. `epoch` is the lowest `arrival - k * period` seen over the last
second: bytes can arrive late (USB and scheduler buffering) but never early, so the minimum is the
least-delayed arrival, and a sliding window lets it recover after lost samples. In dense mode
the arrival of a capsule completes its 40 samples, so k counts them up to the end of the last
capsule received (the held one, which waits for its successor before it can be decoded).

Scan modes (`start_scan(mode=...)`): 'standard' (SCAN, the default), 'dense' (EXPRESS_SCAN in the
device's dense-capsule mode, "DenseBoost" on a C1), 'typical' (whatever the device names typical,
as the SDK's `startScan(false, true)` does), or a scan-mode id from `get_lidar_conf()`. Standard
stays the default although a C1 reports DenseBoost as typical: nodes carry a real quality, their
own angle and 0.25 mm range steps, and arrive 5 bytes at a time; capsules have no quality (the
SDK's constant 47 is reported), 1 mm steps, angles interpolated across 40 samples, and one capsule
(8 ms) more latency, since each needs its successor. Both give 5000 samples/s on a C1.
"""

from __future__ import annotations

import dataclasses
import errno
import threading
import time
from collections import deque
import numpy as np
import serial

from . import protocol as P
from .errors import (LidarDisconnected, LidarError, LidarHealthError, LidarPortError,
                     LidarPortNotFound, LidarProtocolError, LidarStateError, LidarStreamStopped,
                     LidarTimeout)
from .plausibility import CheckCounters, SampleCheck, select
from .ports import find_c1_port
from .samples import LidarConf, LidarHealth, LidarInfo, LidarStats, SampleBlock

__all__ = ["RPLidarC1", "SampleBlock", "LidarInfo", "LidarHealth", "LidarConf", "LidarStats",
           "find_c1_port"]

_ENOTTY_LIKE = (errno.ENOTTY, errno.EINVAL)
try:  # pyserial's flush and line settings raise termios.error (no OSError) on a port that is gone
    import termios
    _PORT_ERRORS: tuple = (OSError, serial.SerialException, termios.error)
except ImportError:  # not POSIX
    _PORT_ERRORS = (OSError, serial.SerialException)


class RPLidarC1:
    """An RPLIDAR C1 on a serial port (460800 8N1). `port=None` auto-detects the CP210x.

    `latency_s`: the delay from measurement to the sample's first byte leaving the device;
    None uses the SDK's model (1.5 sample periods plus the transmission of one 5-byte node or, in
    dense mode, of one 84-byte capsule, measured from its last sample).
    `stream_timeout_s`: how long a running stream may stay silent before `LidarStreamStopped`;
    `spinup_timeout_s`: how long the first sample may take after the scan descriptor (the motor
    spins up first).
    `sample_check`: the plausibility check of standard nodes (`plausibility.SampleCheck`; its
    thresholds are copied for every scan), or None to emit what the decoder gives.
    """

    def __init__(self, port: str | None = None, baudrate: int = 460800, *,
                 timeout_s: float = 1.0, latency_s: float | None = None,
                 stream_timeout_s: float = 1.0, spinup_timeout_s: float = 5.0,
                 reset_wait_s: float = 1.0, max_queued_samples: int = 5000 * 60,
                 decoder: P.NodeDecoder | None = None,
                 sample_check: SampleCheck | None = SampleCheck()):
        self.port = port
        self.baudrate = baudrate
        self.timeout_s = timeout_s
        self.latency_s = latency_s
        self.stream_timeout_s = stream_timeout_s
        self.spinup_timeout_s = spinup_timeout_s
        self.reset_wait_s = reset_wait_s
        self.max_queued_samples = max_queued_samples
        self._decoder_template = decoder
        self._check_template = sample_check
        self._ser: serial.Serial | None = None
        self._rx = bytearray()  # bytes read but not yet consumed (request/answer mode)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._queue: deque[SampleBlock] = deque()
        self._queued = 0
        self._error: LidarError | None = None
        self._scanning = False
        self._period_s = 200e-6
        self._dense = False
        self._reset_counters()

    # -- connection ------------------------------------------------------------------------------
    def open(self) -> "RPLidarC1":
        if self._ser is not None:
            return self
        if self.port is None:
            self.port = find_c1_port()
        ser = serial.Serial()
        ser.port = self.port
        ser.baudrate = self.baudrate
        ser.bytesize, ser.parity, ser.stopbits = serial.EIGHTBITS, serial.PARITY_NONE, serial.STOPBITS_ONE
        ser.timeout = 0.05  # every blocking read is short; deadlines are kept above it
        ser.write_timeout = max(self.timeout_s, 0.5)
        try:
            ser.open()
        except serial.SerialException as e:
            code = getattr(e, "errno", None)
            if code == errno.ENOENT:
                raise LidarPortNotFound(f"{self.port}: no such serial port (is the LiDAR plugged "
                                        "in? is the path right?)") from None
            if code == errno.EACCES:
                raise LidarPortError(f"{self.port}: permission denied (add the user to the "
                                     "'dialout' group)") from None
            raise LidarPortError(f"{self.port}: cannot open: {e}") from None
        # The C1 ignores DTR (no motor control through it); a pseudo-terminal refuses it.
        self._set_line(ser, "dtr", False)
        self._ser = ser
        self._rx.clear()
        self._error = None
        try:
            # A scan left running by a previous client would bury our answers: stop it first.
            self._write(P.encode_request(P.Cmd.STOP))
            time.sleep(0.02)
            self._drain(quiet_s=0.03, max_s=0.3)
        except LidarError:
            self.close()
            raise
        return self

    @staticmethod
    def _set_line(ser, name: str, value: bool) -> None:
        try:
            setattr(ser, name, value)
        except _PORT_ERRORS as e:
            if getattr(e, "errno", None) not in _ENOTTY_LIKE:
                raise

    def close(self) -> None:
        if self._scanning:
            try:
                self.stop_scan()
            except LidarError:
                pass
        self._join_reader()
        if self._ser is not None:
            try:
                self._ser.close()
            except _PORT_ERRORS:
                pass
            self._ser = None

    def __enter__(self) -> "RPLidarC1":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    @property
    def scanning(self) -> bool:
        return self._scanning

    # -- low-level I/O (caller's thread, not scanning) -------------------------------------------
    def _need_idle(self) -> serial.Serial:
        if self._ser is None:
            raise LidarStateError("the LiDAR is not open: call open() first")
        if self._scanning:
            raise LidarStateError("the LiDAR is scanning: call stop_scan() first")
        return self._ser

    def _write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
        except _PORT_ERRORS as e:
            raise LidarDisconnected(f"{self.port}: write failed ({e}); is the LiDAR still "
                                    "connected?") from None

    def _read_some(self) -> bytes:
        ser = self._ser
        try:
            return ser.read(max(1, min(ser.in_waiting, 65536)))
        except _PORT_ERRORS as e:
            raise LidarDisconnected(f"{self.port}: read failed ({e}); is the LiDAR still "
                                    "connected?") from None

    def _drain(self, quiet_s: float, max_s: float) -> bytes:
        """Read and return whatever arrives until `quiet_s` of silence (at most `max_s`)."""
        got = bytearray(self._rx)
        self._rx.clear()
        t_end = time.monotonic() + max_s
        t_quiet = time.monotonic() + quiet_s
        while True:
            now = time.monotonic()
            if now >= t_end or now >= t_quiet:
                return bytes(got)
            data = self._read_some()
            if data:
                got += data
                t_quiet = time.monotonic() + quiet_s

    def _read_answer(self, what: str, expect_type: int, single: bool, timeout_s: float | None):
        """Wait for the descriptor of type `expect_type`; returns (descriptor, payload or b'')."""
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        rx = self._rx
        while True:
            found = P.find_descriptor(rx)
            if found is not None:
                desc, end = found
                if desc.data_type != expect_type or (desc.send_mode == P.SEND_SINGLE) != single:
                    del rx[:end]  # a stale or foreign answer: skip it and keep looking
                    continue
                if not single:
                    del rx[:end]
                    return desc, b""
                if len(rx) >= end + desc.length:
                    payload = bytes(rx[end:end + desc.length])
                    del rx[:end + desc.length]
                    return desc, payload
            else:
                # Nothing complete yet: keep a descriptor that has started, drop the rest.
                i = rx.find(b"\xa5\x5a")
                if i >= 0:
                    del rx[:i]
                elif rx.endswith(b"\xa5"):
                    del rx[:-1]
                else:
                    rx.clear()
            if time.monotonic() >= deadline:
                raise LidarTimeout(f"{self.port}: no answer to {what} within "
                                   f"{self.timeout_s if timeout_s is None else timeout_s:.2f} s "
                                   "(is this an RPLIDAR C1, powered, at 460800 baud?)")
            rx += self._read_some()

    def _request(self, what: str, cmd: int, payload: bytes, expect_type: int,
                 timeout_s: float | None = None) -> bytes:
        self._need_idle()
        self._rx.clear()
        try:
            self._ser.reset_input_buffer()
        except _PORT_ERRORS:
            pass
        self._write(P.encode_request(cmd, payload))
        return self._read_answer(what, expect_type, True, timeout_s)[1]

    # -- requests --------------------------------------------------------------------------------
    def get_info(self) -> LidarInfo:
        return self._decode("GET_INFO", P.decode_info,
                            self._request("GET_INFO", P.Cmd.GET_INFO, b"", P.AnsType.DEVINFO))

    def get_health(self) -> LidarHealth:
        return self._decode("GET_HEALTH", P.decode_health,
                            self._request("GET_HEALTH", P.Cmd.GET_HEALTH, b"", P.AnsType.DEVHEALTH))

    def check_health(self) -> LidarHealth:
        """get_health(), raising LidarHealthError when the device reports an error."""
        h = self.get_health()
        if h.status == P.HEALTH_ERROR:
            raise LidarHealthError(f"{self.port}: the LiDAR reports a health error (code "
                                   f"0x{h.error_code:04X}); power-cycle it or call reset()", h)
        return h

    def get_samplerate(self) -> P.SampleRate:
        return self._decode("GET_SAMPLERATE", P.decode_samplerate,
                            self._request("GET_SAMPLERATE", P.Cmd.GET_SAMPLERATE, b"",
                                          P.AnsType.SAMPLE_RATE))

    def get_conf(self, conf_type: int, mode: int | None = None):
        """One GET_LIDAR_CONF value, decoded (see protocol.decode_conf_value)."""
        what = f"GET_LIDAR_CONF 0x{int(conf_type):02X}"
        payload = self._request(what, P.Cmd.GET_LIDAR_CONF, P.encode_conf_request(conf_type, mode),
                                P.AnsType.GET_LIDAR_CONF)
        got_type, data = self._decode(what, P.decode_conf_answer, payload)
        if got_type != int(conf_type):
            raise LidarProtocolError(f"{self.port}: asked for conf 0x{int(conf_type):X}, got "
                                     f"0x{got_type:X}")
        return self._decode(what, lambda d: P.decode_conf_value(conf_type, d), data)

    def get_lidar_conf(self) -> LidarConf:
        """Mode count, typical mode and every scan mode, as the official SDK reads them."""
        count = self.get_conf(P.ConfType.SCAN_MODE_COUNT)
        typical = self.get_conf(P.ConfType.SCAN_MODE_TYPICAL)
        modes = tuple(P.ScanMode(
            id=m,
            name=self.get_conf(P.ConfType.SCAN_MODE_NAME, m),
            us_per_sample=self.get_conf(P.ConfType.SCAN_MODE_US_PER_SAMPLE, m),
            max_distance_m=self.get_conf(P.ConfType.SCAN_MODE_MAX_DISTANCE, m),
            answer_type=self.get_conf(P.ConfType.SCAN_MODE_ANS_TYPE, m)) for m in range(count))
        return LidarConf(count, typical, modes)

    def _decode(self, what, fn, payload):
        try:
            return fn(payload)
        except P.ProtocolError as e:
            raise LidarProtocolError(f"{self.port}: bad answer to {what}: {e}") from None

    def reset(self) -> str:
        """RESET; waits `reset_wait_s` for the reboot and returns the banner text it discarded."""
        if self._ser is None:
            raise LidarStateError("the LiDAR is not open: call open() first")
        if self._scanning:
            self._join_reader()
            self._scanning = False
        self._write(P.encode_request(P.Cmd.RESET))
        banner = self._drain(quiet_s=self.reset_wait_s, max_s=self.reset_wait_s)
        try:
            self._ser.reset_input_buffer()
        except _PORT_ERRORS:
            pass
        return banner.decode("ascii", "replace")

    # -- scanning --------------------------------------------------------------------------------
    def start_scan(self, force: bool = False, check_health: bool = True,
                   mode: str | int = "standard") -> None:
        """Start scanning and the reader thread.

        `mode`: 'standard' (SCAN, or FORCE_SCAN with `force`), 'dense' (EXPRESS_SCAN in the
        device's dense-capsule mode), 'typical' (the mode the device calls typical), or a scan-mode
        id. The last three read GET_LIDAR_CONF first; a mode whose answer type is standard nodes
        is started with SCAN, as the SDK does.
        """
        if self._scanning:
            return
        self._need_idle()
        if check_health:
            self.check_health()
        express_id, period_s = self._resolve_mode(mode)
        self._period_s = period_s
        self._dense = express_id is not None
        self._rx.clear()
        if self._dense:
            self._write(P.encode_request(P.Cmd.EXPRESS_SCAN, P.encode_express_request(express_id)))
            desc, _ = self._read_answer("EXPRESS_SCAN", P.AnsType.MEASUREMENT_DENSE_CAPSULED,
                                        False, None)
            if desc.length != P.CAPSULE_SIZE:
                raise LidarProtocolError(f"{self.port}: dense descriptor announces {desc.length}-"
                                         f"byte capsules, not {P.CAPSULE_SIZE}")
        else:
            cmd = P.Cmd.FORCE_SCAN if force else P.Cmd.SCAN
            self._write(P.encode_request(cmd))
            desc, _ = self._read_answer("SCAN", P.AnsType.MEASUREMENT, False, None)
            if desc.length != P.NODE_SIZE:
                raise LidarProtocolError(f"{self.port}: scan descriptor announces {desc.length}-"
                                         "byte nodes, a C1 sends 5")
        leftover = bytes(self._rx)
        self._rx.clear()
        self._reset_counters()
        with self._cond:
            self._queue.clear()
            self._queued = 0
            self._error = None
        self._stop.clear()
        self._scanning = True
        self._thread = threading.Thread(target=self._reader, args=(leftover,),
                                        name=f"RPLidarC1 {self.port}", daemon=True)
        self._thread.start()

    def _resolve_mode(self, mode: str | int) -> tuple[int | None, float]:
        """(EXPRESS_SCAN mode id, or None for SCAN; sample period in s) for a `start_scan` mode."""
        if mode == "standard":
            try:
                return None, self.get_samplerate().standard_us * 1e-6 or 200e-6
            except LidarTimeout:
                return None, 200e-6  # the C1's 5 kHz, should an old firmware not answer
        if mode not in ("dense", "typical") and not (isinstance(mode, int)
                                                     and not isinstance(mode, bool)):
            raise ValueError(f"scan mode {mode!r}: use 'standard', 'dense', 'typical' or a mode id")
        try:
            conf = self.get_lidar_conf()
        except LidarTimeout:
            if mode == "typical":
                return self._resolve_mode("standard")  # no GET_LIDAR_CONF: a legacy device
            raise LidarProtocolError(f"{self.port}: the LiDAR does not answer GET_LIDAR_CONF, so "
                                     f"its scan mode {mode!r} cannot be found") from None
        if mode == "typical":
            mode = conf.typical_mode
        elif mode == "dense":
            dense = [m.id for m in conf.modes
                     if m.answer_type == P.AnsType.MEASUREMENT_DENSE_CAPSULED]
            if not dense:
                names = ", ".join(m.name for m in conf.modes)
                raise LidarProtocolError(f"{self.port}: the LiDAR offers no dense-capsule scan "
                                         f"mode (modes: {names})")
            mode = dense[0]
        if not 0 <= mode < len(conf.modes):
            raise LidarProtocolError(f"{self.port}: no scan mode {mode} (the LiDAR has "
                                     f"{len(conf.modes)})")
        m = conf.modes[mode]
        period = m.us_per_sample * 1e-6 or 200e-6
        if m.answer_type == P.AnsType.MEASUREMENT:
            return None, period
        if m.answer_type != P.AnsType.MEASUREMENT_DENSE_CAPSULED:
            raise LidarProtocolError(f"{self.port}: scan mode {m.id} '{m.name}' answers with type "
                                     f"0x{m.answer_type:02X}, which this driver does not decode")
        return m.id, period

    @property
    def scan_mode(self) -> str:
        """'dense' or 'standard': what the current (or last) scan streams."""
        return "dense" if self._dense else "standard"

    def stop_scan(self) -> None:
        if not self._scanning:
            return
        self._join_reader()
        self._scanning = False
        if self._error is not None and isinstance(self._error, LidarDisconnected):
            return
        self._write(P.encode_request(P.Cmd.STOP))
        time.sleep(0.01)  # the C1 needs >= 1 ms to act on STOP
        self._drain(quiet_s=0.03, max_s=0.5)  # nodes already on their way

    def _join_reader(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def read(self, timeout_s: float = 1.0) -> SampleBlock | None:
        """All samples decoded since the last call, waiting up to `timeout_s` for some.

        None on timeout. Raises the reader's error (LidarDisconnected, LidarStreamStopped) once
        the samples decoded before it have been taken.
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                if self._error is not None:
                    raise self._error
                if not self._scanning:
                    raise LidarStateError("read() needs a running scan: call start_scan() first")
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)
            blocks = list(self._queue)
            self._queue.clear()
            self._queued = 0
        return SampleBlock.concat(blocks)

    def stats(self) -> LidarStats:
        d = self._decoder.counters
        if self._dense:
            dense = dict(scan_mode="dense", bad_capsules=d.bad_capsules,
                         checksum_errors=d.checksum_errors,
                         dropped_capsules=d.orphaned + d.angle_rejects)
            bad_nodes = d.bad_capsules + d.orphaned + d.angle_rejects  # capsules, not nodes
        else:
            dense = {}
            bad_nodes = d.bad_nodes
        c = self._check.counters if self._check is not None else CheckCounters()
        now = time.monotonic()
        recent = [(t, c) for t, c in list(self._rate_window) if t >= now - 1.0]
        rate = 0.0
        if len(recent) >= 2 and recent[-1][0] > recent[0][0]:
            # samples after the first arrival, over the time they took to arrive
            rate = sum(c for _, c in recent[1:]) / (recent[-1][0] - recent[0][0])
        rev_t = list(self._rev_times)
        rpm = 0.0
        if len(rev_t) >= 2:
            rpm = 60.0 * (len(rev_t) - 1) / (rev_t[-1] - rev_t[0])
        return LidarStats(
            scanning=self._scanning, samples=self._samples,
            revolutions=max(0, self._start_flags - 1), samples_per_s=rate,
            rpm=rpm, bytes_received=d.bytes_in, dropped_bytes=d.dropped_bytes,
            bad_nodes=bad_nodes, angle_rejects=d.angle_rejects, resyncs=d.resyncs,
            queue_overflow_samples=self._overflow,
            error=None if self._error is None else str(self._error), implausible_samples=c.dropped,
            range_spikes=c.range_spikes, angle_jumps=c.angle_jumps, false_starts=c.false_starts, **dense)

    # -- the reader thread -----------------------------------------------------------------------
    def _reset_counters(self) -> None:
        tpl = self._decoder_template
        if self._dense:
            self._decoder = P.CapsuleDecoder()
        else:
            self._decoder = P.NodeDecoder() if tpl is None else P.NodeDecoder(
                tpl.max_step_deg, tpl.max_back_deg, tpl.min_chain)
        ct = self._check_template
        self._check = None if self._dense or ct is None else dataclasses.replace(ct, counters=CheckCounters())
        self._samples = 0
        self._start_flags = 0
        self._overflow = 0
        self._rate_window: deque[tuple[float, int]] = deque(maxlen=4096)
        self._rev_times: deque[float] = deque(maxlen=6)

    def _fail(self, err: LidarError) -> None:
        with self._cond:
            self._error = err
            self._cond.notify_all()

    def _reader(self, leftover: bytes) -> None:
        period = self._period_s
        unit_bytes = P.CAPSULE_SIZE if self._dense else P.NODE_SIZE
        latency = (1.5 * period + unit_bytes * 10 / self.baudrate) if self.latency_s is None \
            else self.latency_s
        decoder, check = self._decoder, self._check
        pending = (lambda: decoder.pending_samples) if self._dense else (lambda: check.pending if check else 0)
        k_next = 0  # index of the next decided sample on the device's sample grid
        epoch = None
        epochs: deque[tuple[float, float]] = deque()  # (arrival, arrival - k*period), for the min
        t_scan = time.monotonic()
        t_last_sample = None
        last_t = -np.inf
        ser = self._ser
        data = leftover
        try:
            while not self._stop.is_set():
                if not data:
                    try:
                        data = ser.read(max(1, min(ser.in_waiting, 65536)))
                    except (*_PORT_ERRORS, TypeError, AttributeError) as e:
                        self._fail(LidarDisconnected(
                            f"{self.port}: the LiDAR stopped responding: read failed ({e}); "
                            "check the USB cable"))
                        return
                now = time.monotonic()
                if not data and check is not None and check.pending and epoch is not None:
                    data = None  # a pause: decide the held nodes without their successors
                if not data and data is not None:
                    if t_last_sample is None:
                        if now - t_scan > self.spinup_timeout_s:
                            self._fail(LidarStreamStopped(
                                f"{self.port}: no samples {self.spinup_timeout_s:.1f} s after "
                                "starting the scan (motor not spinning? health error?)"))
                            return
                    elif now - t_last_sample > self.stream_timeout_s:
                        self._fail(LidarStreamStopped(
                            f"{self.port}: the scan stream stopped (no samples for "
                            f"{self.stream_timeout_s:.1f} s; motor stalled or link lost)"))
                        return
                    continue
                if data is None:
                    nodes, keep = check.check(P.Nodes.empty(), final=True)
                else:
                    nodes = decoder.feed(data)
                    keep = None
                    if check is not None:
                        nodes, keep = check.check(nodes)
                final = data is None
                data = b""
                n = len(nodes)
                if not n:
                    continue
                if not final:
                    k_last = k_next + n + pending() - 1
                    epochs.append((now, now - k_last * period))
                    while epochs[0][0] < now - 1.0:
                        epochs.popleft()
                    epoch = min(e for _, e in epochs)
                k = np.arange(k_next, k_next + n, dtype=np.float64)
                k_next += n
                t = epoch + k * period - latency
                if keep is not None and not keep.all():
                    nodes, t = select(nodes, keep), t[keep]
                    n = len(nodes)
                    if not n:
                        continue
                if t[0] <= last_t:
                    # The epoch moved down (a less-delayed arrival): keep time increasing.
                    t = np.maximum(t, last_t + 1e-6 * (1 + np.arange(n)))
                last_t = float(t[-1])
                t_last_sample = now
                start = nodes.start_flag
                block = SampleBlock(t=t, angle_deg=nodes.angle_deg, range_m=nodes.range_m,
                                    quality=np.array(nodes.quality, np.uint8),
                                    start_flag=start.copy())
                self._samples += n
                self._rate_window.append((now, n))
                n_start = int(np.count_nonzero(start))
                if n_start:
                    self._start_flags += n_start
                    self._rev_times.extend(t[start].tolist())
                with self._cond:
                    self._queue.append(block)
                    self._queued += n
                    while self._queued > self.max_queued_samples and len(self._queue) > 1:
                        dropped = self._queue.popleft()
                        self._queued -= len(dropped)
                        self._overflow += len(dropped)
                    self._cond.notify_all()
        except Exception as e:  # never die silently: whatever broke is surfaced by read()
            self._fail(LidarError(f"{self.port}: LiDAR reader failed: {type(e).__name__}: {e}"))
