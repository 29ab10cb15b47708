"""The RPLIDAR C1 wire format: pure encoders and decoders, shared by the driver and the emulator.

Everything here works on `bytes` and numpy arrays; nothing touches a port or a clock. Layouts
follow Slamtec's SDK headers (`sl_lidar_cmd.h`, `sl_lidar_protocol.h`); see
../shared/docs/rplidar-c1.md. All multi-byte fields are little-endian.

The stream decoder (`NodeDecoder`) is the performance-critical part: it checks whole buffers with
numpy, staying on the current 5-byte alignment as long as nodes pass the S/S-bar and C checks and
the angle advances plausibly, and only searches byte-wise for a new alignment where that breaks.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

# --- framing -------------------------------------------------------------------------------------

REQUEST_SYNC = 0xA5
ANSWER_SYNC1 = 0xA5
ANSWER_SYNC2 = 0x5A
CMD_HAS_PAYLOAD = 0x80
DESCRIPTOR_SIZE = 7
NODE_SIZE = 5
SEND_SINGLE = 0
SEND_MULTIPLE = 1

ANGLE_Q6_FULL_TURN = 360 * 64  # 23040: standard-node angles are q6 degrees
DIST_Q2_PER_M = 4000.0  # distance_q2 is millimetres * 4


class Cmd(IntEnum):
    STOP = 0x25
    SCAN = 0x20
    FORCE_SCAN = 0x21
    RESET = 0x40
    GET_INFO = 0x50
    GET_HEALTH = 0x52
    GET_SAMPLERATE = 0x59
    EXPRESS_SCAN = 0x82
    GET_LIDAR_CONF = 0x84
    SET_LIDAR_CONF = 0x85
    HQ_MOTOR_SPEED_CTRL = 0xA8
    SET_MOTOR_PWM = 0xF0
    GET_ACC_BOARD_FLAG = 0xFF


KNOWN_COMMANDS = frozenset(int(c) for c in Cmd)


class AnsType(IntEnum):
    DEVINFO = 0x04
    DEVHEALTH = 0x06
    SAMPLE_RATE = 0x15
    GET_LIDAR_CONF = 0x20
    SET_LIDAR_CONF = 0x21
    MEASUREMENT = 0x81
    MEASUREMENT_DENSE_CAPSULED = 0x85
    ACC_BOARD_FLAG = 0xFF


class ConfType(IntEnum):
    DESIRED_ROT_FREQ = 0x01  # u16 rpm, u16 pwm_ref: the SDK asks for it when starting the motor
    SCAN_MODE_COUNT = 0x70
    SCAN_MODE_US_PER_SAMPLE = 0x71
    SCAN_MODE_MAX_DISTANCE = 0x74
    SCAN_MODE_ANS_TYPE = 0x75
    SCAN_MODE_TYPICAL = 0x7C
    SCAN_MODE_NAME = 0x7F


# Conf types that are asked per scan mode (payload: u32 type, u16 mode id).
PER_MODE_CONF = frozenset({ConfType.SCAN_MODE_US_PER_SAMPLE, ConfType.SCAN_MODE_MAX_DISTANCE,
                           ConfType.SCAN_MODE_ANS_TYPE, ConfType.SCAN_MODE_NAME})

HEALTH_GOOD, HEALTH_WARNING, HEALTH_ERROR = 0, 1, 2


class ProtocolError(ValueError):
    """Bytes that cannot be what the C1 sends (wrong size, wrong type)."""


# --- requests ------------------------------------------------------------------------------------

def checksum(data: bytes) -> int:
    """XOR of all bytes (the request checksum covers A5 through the last payload byte)."""
    c = 0
    for byte in data:
        c ^= byte
    return c


def encode_request(cmd: int, payload: bytes = b"") -> bytes:
    """`A5 cmd`, or `A5 cmd size payload checksum` for commands with bit 0x80 set."""
    cmd = int(cmd)
    if not cmd & CMD_HAS_PAYLOAD:
        if payload:
            raise ValueError(f"command 0x{cmd:02X} carries no payload")
        return bytes((REQUEST_SYNC, cmd))
    if len(payload) > 255:
        raise ValueError("request payload longer than 255 bytes")
    head = bytes((REQUEST_SYNC, cmd, len(payload))) + bytes(payload)
    return head + bytes((checksum(head),))


@dataclass(frozen=True)
class Request:
    cmd: int
    payload: bytes = b""


class RequestParser:
    """Splits the byte stream a host sends into requests (the emulator's side).

    Stray bytes between requests are skipped and counted: some clients append a checksum to
    every command, and a host may send anything while it resynchronises. A bad checksum or an
    unknown command byte makes the parser slide one byte and look for the next A5.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.stray_bytes = 0
        self.bad_checksums = 0

    def clear(self) -> None:
        self.stray_bytes += len(self._buf)
        self._buf.clear()

    @property
    def pending(self) -> int:
        return len(self._buf)

    def feed(self, data: bytes) -> list[Request]:
        buf = self._buf
        buf += data
        out: list[Request] = []
        i = 0
        n = len(buf)
        while i < n:
            if buf[i] != REQUEST_SYNC:
                i += 1
                self.stray_bytes += 1
                continue
            if i + 1 >= n:
                break
            cmd = buf[i + 1]
            if cmd not in KNOWN_COMMANDS:
                i += 1
                self.stray_bytes += 1
                continue
            if not cmd & CMD_HAS_PAYLOAD:
                out.append(Request(cmd))
                i += 2
                continue
            if i + 2 >= n:
                break
            size = buf[i + 2]
            end = i + 3 + size + 1
            if end > n:
                break
            if checksum(buf[i:end - 1]) != buf[end - 1]:
                self.bad_checksums += 1
                self.stray_bytes += 1
                i += 1
                continue
            out.append(Request(cmd, bytes(buf[i + 3:end - 1])))
            i = end
        del buf[:i]
        return out


# --- answers -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Descriptor:
    length: int
    send_mode: int
    data_type: int


def encode_descriptor(length: int, send_mode: int, data_type: int) -> bytes:
    if not 0 <= length < (1 << 30):
        raise ValueError("descriptor length must fit in 30 bits")
    word = (length & 0x3FFFFFFF) | ((send_mode & 0x3) << 30)
    return struct.pack("<BBIB", ANSWER_SYNC1, ANSWER_SYNC2, word, data_type)


def decode_descriptor(raw: bytes) -> Descriptor:
    if len(raw) != DESCRIPTOR_SIZE or raw[0] != ANSWER_SYNC1 or raw[1] != ANSWER_SYNC2:
        raise ProtocolError(f"not a response descriptor: {bytes(raw).hex(' ')}")
    _, _, word, data_type = struct.unpack("<BBIB", raw)
    return Descriptor(word & 0x3FFFFFFF, word >> 30, data_type)


def find_descriptor(buf: bytes | bytearray, start: int = 0) -> tuple[Descriptor, int] | None:
    """First descriptor at or after `start`: (descriptor, index just past it), or None.

    Resynchronises on A5 then 5A, so leftover stream bytes before an answer are skipped.
    """
    i = buf.find(b"\xa5\x5a", start)
    if i < 0 or i + DESCRIPTOR_SIZE > len(buf):
        return None
    return decode_descriptor(bytes(buf[i:i + DESCRIPTOR_SIZE])), i + DESCRIPTOR_SIZE


def encode_answer(data_type: int, payload: bytes, send_mode: int = SEND_SINGLE) -> bytes:
    return encode_descriptor(len(payload), send_mode, data_type) + bytes(payload)


SCAN_DESCRIPTOR = encode_descriptor(NODE_SIZE, SEND_MULTIPLE, AnsType.MEASUREMENT)


@dataclass(frozen=True)
class DeviceInfo:
    model: int
    firmware_major: int
    firmware_minor: int
    hardware: int
    serial: bytes

    @property
    def firmware(self) -> str:
        return f"{self.firmware_major}.{self.firmware_minor:02d}"

    @property
    def serial_hex(self) -> str:
        # The SDK and Slamtec's tools print the 16 serial bytes in order as upper-case hex.
        return self.serial.hex().upper()


def encode_info(info: DeviceInfo) -> bytes:
    if len(info.serial) != 16:
        raise ValueError("the serial number is 16 bytes")
    # firmware_version is one u16 in the SDK: minor in the low byte, major in the high byte.
    return struct.pack("<BBBB16s", info.model, info.firmware_minor, info.firmware_major,
                       info.hardware, info.serial)


def decode_info(payload: bytes) -> DeviceInfo:
    if len(payload) < 20:
        raise ProtocolError(f"device info is 20 bytes, got {len(payload)}")
    model, minor, major, hw, serial = struct.unpack("<BBBB16s", payload[:20])
    return DeviceInfo(model, major, minor, hw, serial)


@dataclass(frozen=True)
class Health:
    status: int
    error_code: int

    @property
    def status_name(self) -> str:
        return {HEALTH_GOOD: "good", HEALTH_WARNING: "warning", HEALTH_ERROR: "error"}.get(
            self.status, f"unknown({self.status})")


def encode_health(h: Health) -> bytes:
    return struct.pack("<BH", h.status, h.error_code)


def decode_health(payload: bytes) -> Health:
    if len(payload) < 3:
        raise ProtocolError(f"health is 3 bytes, got {len(payload)}")
    status, code = struct.unpack("<BH", payload[:3])  # error code little-endian, as in the SDK
    return Health(status, code)


@dataclass(frozen=True)
class SampleRate:
    standard_us: int
    express_us: int


def encode_samplerate(r: SampleRate) -> bytes:
    return struct.pack("<HH", r.standard_us, r.express_us)


def decode_samplerate(payload: bytes) -> SampleRate:
    if len(payload) < 4:
        raise ProtocolError(f"sample rate is 4 bytes, got {len(payload)}")
    return SampleRate(*struct.unpack("<HH", payload[:4]))


def encode_conf_request(conf_type: int, mode: int | None = None) -> bytes:
    """GET_LIDAR_CONF payload: u32 type, then u16 mode id for the per-mode types."""
    payload = struct.pack("<I", conf_type)
    if mode is not None:
        payload += struct.pack("<H", mode)
    return payload


def decode_conf_request(payload: bytes) -> tuple[int, int | None]:
    if len(payload) < 4:
        raise ProtocolError(f"GET_LIDAR_CONF payload is at least 4 bytes, got {len(payload)}")
    conf_type = struct.unpack("<I", payload[:4])[0]
    mode = struct.unpack("<H", payload[4:6])[0] if len(payload) >= 6 else None
    return conf_type, mode


def encode_conf_answer(conf_type: int, data: bytes) -> bytes:
    """The answer payload echoes the u32 type, then the value bytes."""
    return struct.pack("<I", conf_type) + bytes(data)


def decode_conf_answer(payload: bytes) -> tuple[int, bytes]:
    if len(payload) < 4:
        raise ProtocolError(f"GET_LIDAR_CONF answer is at least 4 bytes, got {len(payload)}")
    return struct.unpack("<I", payload[:4])[0], bytes(payload[4:])


@dataclass(frozen=True)
class ScanMode:
    id: int
    name: str
    us_per_sample: float  # sent as u32 q8
    max_distance_m: float  # sent as u32 q8 metres
    answer_type: int


def encode_conf_value(conf_type: int, value) -> bytes:
    """Value bytes for a conf type (the inverse of `decode_conf_value`)."""
    t = int(conf_type)
    if t in (ConfType.SCAN_MODE_COUNT, ConfType.SCAN_MODE_TYPICAL):
        return struct.pack("<H", int(value))
    if t in (ConfType.SCAN_MODE_US_PER_SAMPLE, ConfType.SCAN_MODE_MAX_DISTANCE):
        return struct.pack("<I", int(round(float(value) * 256)))
    if t == ConfType.SCAN_MODE_ANS_TYPE:
        return struct.pack("<B", int(value))
    if t == ConfType.SCAN_MODE_NAME:
        return str(value).encode("ascii") + b"\0"
    if t == ConfType.DESIRED_ROT_FREQ:
        rpm, pwm = value
        return struct.pack("<HH", int(rpm), int(pwm))
    raise ValueError(f"no encoding known for conf type 0x{t:X}")


def decode_conf_value(conf_type: int, data: bytes):
    t = int(conf_type)
    try:
        if t in (ConfType.SCAN_MODE_COUNT, ConfType.SCAN_MODE_TYPICAL):
            return struct.unpack("<H", data[:2])[0]
        if t in (ConfType.SCAN_MODE_US_PER_SAMPLE, ConfType.SCAN_MODE_MAX_DISTANCE):
            return struct.unpack("<I", data[:4])[0] / 256.0
        if t == ConfType.SCAN_MODE_ANS_TYPE:
            return data[0]
        if t == ConfType.SCAN_MODE_NAME:
            return data.split(b"\0", 1)[0].decode("ascii", "replace")
        if t == ConfType.DESIRED_ROT_FREQ:
            return struct.unpack("<HH", data[:4])
    except (struct.error, IndexError):
        raise ProtocolError(f"conf 0x{t:X}: value too short ({len(data)} bytes)") from None
    return bytes(data)


# --- standard scan nodes -------------------------------------------------------------------------

def encode_nodes(angle_deg, range_m, quality, start_flag) -> bytes:
    """Pack samples into 5-byte standard nodes (vectorised).

    Angles wrap into [0, 360), ranges clip to the u16 q2 field (0 = no return), quality clips
    to 6 bits.
    """
    angle_q6 = np.rint(np.asarray(angle_deg, dtype=np.float64) * 64.0).astype(np.int64)
    angle_q6 %= ANGLE_Q6_FULL_TURN
    dist_q2 = np.clip(np.rint(np.asarray(range_m, dtype=np.float64) * DIST_Q2_PER_M), 0, 0xFFFF)
    dist_q2 = dist_q2.astype(np.uint16)
    q = np.clip(np.asarray(quality), 0, 63).astype(np.uint8)
    s = np.asarray(start_flag, dtype=bool).astype(np.uint8)
    n = angle_q6.shape[0]
    if not (dist_q2.shape[0] == q.shape[0] == s.shape[0] == n):
        raise ValueError("angle_deg, range_m, quality and start_flag must have the same length")
    out = np.empty((n, NODE_SIZE), dtype=np.uint8)
    out[:, 0] = (q << 2) | ((1 - s) << 1) | s
    word = ((angle_q6 << 1) | 1).astype(np.uint16)
    out[:, 1] = word & 0xFF
    out[:, 2] = word >> 8
    out[:, 3] = dist_q2 & 0xFF
    out[:, 4] = dist_q2 >> 8
    return out.tobytes()


class _Q6Angles:
    """What every decoded sample set shares: its length and its angles (`angle_q6`, 1/64 deg)."""

    angle_q6: np.ndarray

    def __len__(self) -> int:
        return self.angle_q6.shape[0]

    @property
    def angle_deg(self) -> np.ndarray:
        return self.angle_q6 * (1.0 / 64.0)


@dataclass
class Nodes(_Q6Angles):
    """Decoded standard nodes. `offset` is each node's first byte in the stream (absolute)."""
    angle_q6: np.ndarray  # uint16
    dist_q2: np.ndarray  # uint16
    quality: np.ndarray  # uint8, 0..63
    start_flag: np.ndarray  # bool
    offset: np.ndarray  # int64

    @property
    def range_m(self) -> np.ndarray:
        return self.dist_q2 * (1.0 / DIST_Q2_PER_M)

    @staticmethod
    def empty() -> "Nodes":
        return Nodes(np.empty(0, np.uint16), np.empty(0, np.uint16), np.empty(0, np.uint8),
                     np.empty(0, bool), np.empty(0, np.int64))

    @staticmethod
    def concat(parts: list["Nodes"]) -> "Nodes":
        if not parts:
            return Nodes.empty()
        if len(parts) == 1:
            return parts[0]
        return Nodes(*(np.concatenate([getattr(p, f) for p in parts])
                       for f in ("angle_q6", "dist_q2", "quality", "start_flag", "offset")))


def decode_nodes(raw: bytes) -> tuple[Nodes, np.ndarray]:
    """Decode an aligned run of nodes without resynchronising: (nodes, checks_ok mask)."""
    k = len(raw) // NODE_SIZE
    b = np.frombuffer(raw, dtype=np.uint8, count=k * NODE_SIZE).reshape(k, NODE_SIZE)
    nodes = _fields(raw, 0, k, 0)
    ok = (((b[:, 0] ^ (b[:, 0] >> 1)) & b[:, 1] & 1) == 1) & (nodes.angle_q6 < ANGLE_Q6_FULL_TURN)
    return nodes, ok


def _u16_at(buf: bytes, offset: int, count: int) -> np.ndarray:
    """The u16 little-endian field at `offset` of each of `count` consecutive 5-byte nodes."""
    return np.ndarray((count,), dtype="<u2", buffer=buf, offset=offset, strides=(NODE_SIZE,))


def _fields(buf: bytes, start: int, count: int, stream_base: int) -> Nodes:
    b0 = np.ndarray((count,), dtype=np.uint8, buffer=buf, offset=start, strides=(NODE_SIZE,))
    return Nodes(
        angle_q6=_u16_at(buf, start + 1, count) >> 1,
        dist_q2=_u16_at(buf, start + 3, count),
        quality=b0 >> 2,
        start_flag=(b0 & 1).view(bool),
        offset=np.arange(stream_base + start, stream_base + start + NODE_SIZE * count,
                         NODE_SIZE, dtype=np.int64),
    )


@dataclass
class DecoderCounters:
    bytes_in: int = 0
    nodes_out: int = 0
    dropped_bytes: int = 0  # bytes that did not end up in an emitted node
    bad_nodes: int = 0  # nodes rejected at the expected position (failed checks or angle jump)
    angle_rejects: int = 0  # of those, nodes that passed the check bits but jumped in angle
    suspect_drops: int = 0  # last node before a misalignment, dropped because it may hold it
    resyncs: int = 0  # times a new alignment had to be searched for


@dataclass
class NodeDecoder:
    """Incremental, vectorised decoder of a standard-scan node stream with resynchronisation.

    Rules (why each exists):
    - A node needs S != S-bar, C == 1 and angle < 360 deg: the protocol's own checks.
    - Consecutive nodes must advance by at most `max_step_deg` (or go back at most
      `max_back_deg`, for jitter), modulo 360: the check bits pass on a quarter of random byte
      offsets, and a byte inserted inside a node leaves its first two bytes valid.
    - A new alignment is taken only where `min_chain` consecutive nodes pass all of that, so
      garbage does not lock the decoder onto a false phase.
    - When the new alignment starts 1..4 bytes after (or overlapping) the last accepted node,
      that node is dropped: a byte inserted or lost inside it shifted the stream, and its
      distance (which no check covers) is most likely wrong.
    The last accepted node is always held back until the bytes after it decide its fate, and a
    short tail is carried to the next `feed`, so results do not depend on how reads split.
    """

    max_step_deg: float = 3.0
    max_back_deg: float = 1.0
    min_chain: int = 4
    counters: DecoderCounters = field(default_factory=DecoderCounters)

    def __post_init__(self) -> None:
        self._step_q6 = int(round(self.max_step_deg * 64))
        self._back_q6 = int(round(self.max_back_deg * 64))
        self.reset()

    # States of the carried bytes: SEARCH (no alignment known), ALIGNED (carry starts with the
    # held node, verified and linked), RESYNC (carry starts with a held node after which the
    # chain broke: search for the new alignment from its second byte).
    _SEARCH, _ALIGNED, _RESYNC = 0, 1, 2

    def reset(self, stream_offset: int = 0) -> None:
        """Forget the stream (a new scan starts); the next byte has stream offset `stream_offset`."""
        self._carry = b""
        self._carry_base = stream_offset
        self._state = self._SEARCH
        self._last_end = stream_offset

    @property
    def stream_offset(self) -> int:
        """Offset of the next byte `feed` will receive."""
        return self._carry_base + len(self._carry)

    def _plausible(self, d: np.ndarray) -> np.ndarray:
        """Angle steps (int arrays, q6, in (-23040, 23040)) within [-back, +step] modulo 360."""
        d = d + self._back_q6
        d += (d < 0) * ANGLE_Q6_FULL_TURN
        return (d <= self._step_q6 + self._back_q6) | (d >= ANGLE_Q6_FULL_TURN)

    def _plausible_u16(self, a1: np.ndarray, a0: np.ndarray) -> np.ndarray:
        """Same test on uint16 angles without widening: the fast path's inner loop."""
        w = self._step_q6 + self._back_q6
        d = a1 - a0  # wraps modulo 65536
        d += np.uint16(self._back_q6)
        near = d <= w
        d -= np.uint16(65536 - ANGLE_Q6_FULL_TURN)  # the step across 360 -> 0 either way
        return near | (d <= w)

    def feed(self, data: bytes) -> Nodes:
        """Decode what `data` completes; returns the nodes that are now decided."""
        self.counters.bytes_in += len(data)
        buf = self._carry + bytes(data) if self._carry else bytes(data)
        base = self._carry_base
        n = len(buf)
        cnt = self.counters
        parts: list[Nodes] = []
        pos = 0
        state = self._state
        horizon = NODE_SIZE * self.min_chain + NODE_SIZE - 1
        block = _BLOCK_NODES
        while True:
            if state == self._ALIGNED:
                avail = (n - pos) // NODE_SIZE
                if avail < 2:
                    break
                # Blocks keep the work in cache; they start small after a resync so that a
                # corrupt stream does not pay for checking a long block per error.
                k = min(avail, block)
                f = _fields(buf, pos, k, base)
                a = f.angle_q6
                ok = _CHECK_LUT[_u16_at(buf, pos + NODE_SIZE, k - 1)]  # S/S-bar and C at once
                ok &= a[1:] < ANGLE_Q6_FULL_TURN
                good = ok & self._plausible_u16(a[1:], a[:-1])
                if good.all():
                    parts.append(_slice(f, 0, k - 1))
                    pos += NODE_SIZE * (k - 1)
                    if k == avail:
                        break  # the last node stays held in the carry
                    block = min(block * 4, _BLOCK_NODES)
                    continue
                bad = np.flatnonzero(~good)
                j = int(bad[0])  # node j+1 broke the chain; node j is held
                cnt.bad_nodes += 1
                cnt.resyncs += 1
                if ok[j]:
                    cnt.angle_rejects += 1
                if j:
                    parts.append(_slice(f, 0, j))
                pos += NODE_SIZE * j
                state = self._RESYNC
            held = pos if state == self._RESYNC else -1
            search_from = held + 1 if held >= 0 else pos
            c = self._find_chain(buf, search_from)
            if c < 0:
                if held >= 0 and n - (held + NODE_SIZE) >= NODE_SIZE - 1 + horizon:
                    # No chain can start within 4 bytes after the held node any more: keep it.
                    parts.append(_fields(buf, held, 1, base))
                    held = -1
                if held >= 0:
                    pos = held  # still undecided: carry from the held node, stay in RESYNC
                else:
                    pos = max(search_from, n - horizon)
                    state = self._SEARCH
                break
            if held >= 0:
                gap = c - (held + NODE_SIZE)
                if gap < 0 or 1 <= gap <= NODE_SIZE - 1:
                    cnt.suspect_drops += 1
                    cnt.bad_nodes += 1
                else:
                    parts.append(_fields(buf, held, 1, base))
            pos = c
            state = self._ALIGNED
            block = 64
        self._state = state
        return self._finish(buf, base, pos, parts)

    def _finish(self, buf: bytes, base: int, pos: int, parts: list[Nodes]) -> Nodes:
        out = Nodes.concat(parts)
        if len(out):
            # Bytes between emitted nodes (and before the first) were dropped.
            starts = out.offset
            gaps = np.diff(starts) - NODE_SIZE
            self.counters.dropped_bytes += int(starts[0] - self._last_end) + int(gaps.sum())
            self._last_end = int(starts[-1]) + NODE_SIZE
            self.counters.nodes_out += len(out)
        self._carry = buf[pos:]
        self._carry_base = base + pos
        return out

    def _find_chain(self, buf: bytes, start: int) -> int:
        """Buffer index of the first position >= start beginning `min_chain` linked nodes."""
        n = len(buf)
        need = NODE_SIZE * self.min_chain
        w = 64
        while True:
            end = min(n, start + max(w, need))
            if end - start < need:
                return -1
            b = np.frombuffer(buf, np.uint8, end - start, start)
            m = b.shape[0] - (NODE_SIZE - 1)
            b0, b1, b2 = b[:m], b[1:m + 1], b[2:m + 2]
            v = ((b0 ^ (b0 >> 1)) & b1 & 1).astype(bool)
            a = (b1 >> 1).astype(np.int32) | (b2.astype(np.int32) << 7)
            v &= a < ANGLE_Q6_FULL_TURN
            link = v[:-NODE_SIZE] & v[NODE_SIZE:] & self._plausible(a[NODE_SIZE:] - a[:-NODE_SIZE])
            L = m - NODE_SIZE * (self.min_chain - 1)
            r = link[:L].copy()
            for q in range(1, self.min_chain - 1):
                r &= link[NODE_SIZE * q:NODE_SIZE * q + L]
            hit = np.flatnonzero(r)
            if hit.size:
                return start + int(hit[0])
            if end == n:
                return -1
            w *= 4


_BLOCK_NODES = 16384

# Indexed by the u16 (b0 | b1 << 8) of a node: do S != S-bar and C == 1 hold?
_w = np.arange(1 << 16, dtype=np.uint32)
_CHECK_LUT = (((_w ^ (_w >> 1)) & (_w >> 8) & 1) == 1)
del _w


def _slice(f: Nodes, i: int, j: int) -> Nodes:
    return Nodes(f.angle_q6[i:j], f.dist_q2[i:j], f.quality[i:j], f.start_flag[i:j], f.offset[i:j])


# --- dense capsules (EXPRESS_SCAN, answer type 0x85) ---------------------------------------------
#
# 84 bytes: b0 = 0xA0 | cs[3:0], b1 = 0x50 | cs[7:4], u16 start angle q6 (bit 15: S, the first
# capsule after the scan started), 40 x u16 distances in mm; cs = XOR of bytes 2..83. Sample i of
# a capsule lies at start + i * delta / 40, delta = next start - this start (mod 360), so a capsule
# can only be decoded once the next one has arrived. The interpolation below is the integer
# arithmetic of Slamtec's SDK (`handler_capsules.cpp`, dense handler), so both give the same q6
# angles for the same bytes.

CAPSULE_SIZE = 84
CAPSULE_SAMPLES = 40
CAPSULE_SYNC1, CAPSULE_SYNC2 = 0xA, 0x5
CAPSULE_NEW_SCAN = 0x8000
# Capsules carry no quality: the SDK reports 0x2F (on the 0..63 scale of standard nodes) for every
# sample with a return and 0 for none; we do the same so both modes fill `quality` alike.
DENSE_QUALITY = 0x2F
DENSE_DESCRIPTOR = encode_descriptor(CAPSULE_SIZE, SEND_MULTIPLE,
                                     AnsType.MEASUREMENT_DENSE_CAPSULED)
_EXPRESS = struct.Struct("<BHH")


def encode_express_request(mode: int, flags: int = 0, param: int = 0) -> bytes:
    """EXPRESS_SCAN payload: u8 scan mode id, u16 working flags, u16 parameter."""
    return _EXPRESS.pack(int(mode), int(flags), int(param))


def decode_express_request(payload: bytes) -> tuple[int, int, int]:
    if len(payload) < _EXPRESS.size:
        raise ProtocolError(f"EXPRESS_SCAN payload is 5 bytes, got {len(payload)}")
    return _EXPRESS.unpack(payload[:_EXPRESS.size])


def encode_capsules(start_angle_deg, range_m, new_scan=False) -> bytes:
    """Pack capsules (vectorised): start angles (m,), ranges (m, 40) in metres, S flags (m,) or
    one bool. Angles wrap into [0, 360); ranges round to whole millimetres, clipped to u16."""
    q6 = np.rint(np.asarray(start_angle_deg, dtype=np.float64).reshape(-1) * 64.0).astype(np.int64)
    q6 %= ANGLE_Q6_FULL_TURN
    m = q6.shape[0]
    r = np.asarray(range_m, dtype=np.float64)
    if r.size != m * CAPSULE_SAMPLES:
        raise ValueError(f"range_m must hold {CAPSULE_SAMPLES} samples per capsule")
    mm = np.clip(np.rint(r.reshape(m, CAPSULE_SAMPLES) * 1000.0), 0, 0xFFFF).astype("<u2")
    s = np.broadcast_to(np.asarray(new_scan, dtype=bool), (m,)).astype(np.int64)
    out = np.empty((m, CAPSULE_SIZE), dtype=np.uint8)
    out[:, 2:4] = (q6 | (s << 15)).astype("<u2").view(np.uint8).reshape(m, 2)
    out[:, 4:] = mm.view(np.uint8).reshape(m, 2 * CAPSULE_SAMPLES)
    cs = np.bitwise_xor.reduce(out[:, 2:], axis=1)
    out[:, 0] = (CAPSULE_SYNC1 << 4) | (cs & 0xF)
    out[:, 1] = (CAPSULE_SYNC2 << 4) | (cs >> 4)
    return out.tobytes()


@dataclass
class DenseSamples(_Q6Angles):
    """Samples decoded from capsules. `capsule_offset`: stream offset of each source capsule
    (one per 40 samples, in order)."""
    angle_q6: np.ndarray  # int32, [0, 23040)
    dist_mm: np.ndarray  # uint16, 0 = no return
    start_flag: np.ndarray  # bool: first sample of a revolution (the angle wrapped)
    capsule_offset: np.ndarray  # int64

    @property
    def range_m(self) -> np.ndarray:
        return self.dist_mm * 1e-3

    @property
    def quality(self) -> np.ndarray:
        return np.where(self.dist_mm > 0, DENSE_QUALITY, 0).astype(np.uint8)

    @staticmethod
    def empty() -> "DenseSamples":
        return DenseSamples(np.empty(0, np.int32), np.empty(0, np.uint16), np.empty(0, bool),
                            np.empty(0, np.int64))

    @staticmethod
    def concat(parts: list["DenseSamples"]) -> "DenseSamples":
        parts = [p for p in parts if len(p)]
        if not parts:
            return DenseSamples.empty()
        if len(parts) == 1:
            return parts[0]
        return DenseSamples(*(np.concatenate([getattr(p, f) for p in parts])
                              for f in ("angle_q6", "dist_mm", "start_flag", "capsule_offset")))


@dataclass
class CapsuleCounters:
    bytes_in: int = 0
    samples_out: int = 0
    capsules_ok: int = 0  # capsules that passed sync nibbles, checksum and angle range
    bad_capsules: int = 0  # rejected where a capsule was expected (the stream was aligned)
    checksum_errors: int = 0  # of those, sync nibbles right but checksum wrong
    orphaned: int = 0  # valid capsules not decoded: no contiguous successor, or S (encoder reset)
    angle_rejects: int = 0  # valid capsules not decoded: implausible angle step to the successor
    dropped_bytes: int = 0  # bytes not in a decoded capsule
    resyncs: int = 0  # times an alignment had to be searched for after losing it


def _capsule_checks(buf: bytes, pos: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(valid, sync nibbles right) for the k capsules at pos, pos+84, ...; valid = sync nibbles,
    checksum and angle < 360 deg."""
    # Aligned capsules are contiguous: XOR them as 21 u32 words each, then fold to one byte.
    rows = np.frombuffer(buf, dtype="<u4", count=k * (CAPSULE_SIZE // 4), offset=pos)
    x = np.bitwise_xor.reduce(rows.reshape(k, CAPSULE_SIZE // 4), axis=1)
    x ^= x >> 16
    x ^= x >> 8
    b0 = np.ndarray((k,), dtype=np.uint8, buffer=buf, offset=pos, strides=(CAPSULE_SIZE,))
    b1 = np.ndarray((k,), dtype=np.uint8, buffer=buf, offset=pos + 1, strides=(CAPSULE_SIZE,))
    word = np.ndarray((k,), dtype="<u2", buffer=buf, offset=pos + 2, strides=(CAPSULE_SIZE,))
    cs = x.astype(np.uint8) ^ b0 ^ b1  # XOR of all 84 bytes, minus the two sync bytes
    sync = ((b0 >> 4) == CAPSULE_SYNC1) & ((b1 >> 4) == CAPSULE_SYNC2)
    ok = sync & (cs == ((b0 & 0xF) | ((b1 & 0xF) << 4)))
    ok &= (word & 0x7FFF) < ANGLE_Q6_FULL_TURN
    return ok, sync


@dataclass
class CapsuleDecoder:
    """Incremental, vectorised decoder of a dense-capsule stream with resynchronisation.

    Rules (why each exists):
    - A capsule needs the sync nibbles A/5, its checksum and a start angle < 360 deg.
    - While aligned, whole runs of capsules are checked at once; where one fails, the decoder
      searches byte by byte (vectorised over candidate positions) for the next valid capsule.
    - A capsule is decoded only with a successor that starts exactly where it ends: a gap means
      bytes were lost or inserted, so whole capsules may be missing and the angle step across the
      gap would spread the samples wrongly. (The SDK drops it too.)
    - The step to the successor must be at most `max_step_deg` per sample (the SDK allows up to
      100 Hz rotation; a C1 turns at <= 12 Hz, 0.86 deg per sample at 5 kHz), else the capsule is
      dropped: a false capsule found in garbage (1 in 65536 positions passes sync and checksum)
      is unlikely to also line up in angle.
    - A capsule with S set starts a new scan: the one before it is not decoded across the reset.
    The last valid capsule is held until its successor arrives; partial capsules are carried to
    the next `feed`, so results do not depend on how reads split the stream.
    """

    max_step_deg: float = 3.0
    counters: CapsuleCounters = field(default_factory=CapsuleCounters)

    def __post_init__(self) -> None:
        self._max_delta_q8 = int(round(self.max_step_deg * CAPSULE_SAMPLES * 256))
        self.reset()

    def reset(self, stream_offset: int = 0) -> None:
        """Forget the stream (a new scan starts); the next byte has offset `stream_offset`."""
        self._carry = b""
        self._carry_base = stream_offset
        self._aligned = False
        self._held = None  # (start word, distances (40,) uint16, stream offset)
        self._last_angle = None
        self._last_end = stream_offset

    @property
    def pending_samples(self) -> int:
        """Samples received in the held capsule, not yet decodable (they wait for its successor)."""
        return CAPSULE_SAMPLES if self._held is not None else 0

    @property
    def stream_offset(self) -> int:
        return self._carry_base + len(self._carry)

    def feed(self, data: bytes) -> DenseSamples:
        self.counters.bytes_in += len(data)
        buf = self._carry + bytes(data) if self._carry else bytes(data)
        base = self._carry_base
        n = len(buf)
        cnt = self.counters
        parts: list[DenseSamples] = []
        pos = 0
        block = _BLOCK_CAPSULES
        while True:
            if self._aligned:
                avail = (n - pos) // CAPSULE_SIZE
                if avail == 0:
                    break
                # Blocks start small after a resync, so a corrupt stream does not re-check all
                # the rest of a large buffer per error; they grow while the stream stays clean.
                k = min(avail, block)
                ok, sync = _capsule_checks(buf, pos, k)
                bad = np.flatnonzero(~ok)
                j = int(bad[0]) if bad.size else k
                if j:
                    parts.append(self._decode_run(buf, pos, j, base))
                    pos += CAPSULE_SIZE * j
                if j == k:
                    if k == avail:
                        break
                    block = min(4 * block, _BLOCK_CAPSULES)
                    continue
                cnt.bad_capsules += 1
                if sync[j]:
                    cnt.checksum_errors += 1
                self._drop_held()
                self._aligned = False
                cnt.resyncs += 1
                pos += 1
            c = self._find_capsule(buf, pos)
            if c < 0:
                pos = max(pos, n - (CAPSULE_SIZE - 1))
                break
            pos = c
            self._aligned = True
            block = 16
        out = DenseSamples.concat(parts)
        self._carry = buf[pos:]
        self._carry_base = base + pos
        return out

    def _drop_held(self) -> None:
        if self._held is not None:
            self.counters.orphaned += 1
            self._held = None

    def _decode_run(self, buf: bytes, pos: int, j: int, base: int) -> DenseSamples:
        """Decode the held capsule and the first j-1 of j valid contiguous capsules at pos; the
        j-th becomes the held one."""
        cnt = self.counters
        cnt.capsules_ok += j
        words = np.ndarray((j,), dtype="<u2", buffer=buf, offset=pos + 2, strides=(CAPSULE_SIZE,))
        dists = np.ndarray((j, CAPSULE_SAMPLES), dtype="<u2", buffer=buf, offset=pos + 4,
                           strides=(CAPSULE_SIZE, 2))
        offs = base + pos + CAPSULE_SIZE * np.arange(j, dtype=np.int64)
        if self._held is not None:
            hw, hd, ho = self._held
            words = np.concatenate(([hw], words))
            dists = np.concatenate((hd[None, :], dists))
            offs = np.concatenate(([ho], offs))
        last = words.shape[0] - 1
        self._held = (int(words[last]), dists[last].copy(), int(offs[last]))
        if last == 0:
            return DenseSamples.empty()
        w = words.astype(np.int64)
        start_q8 = (w & 0x7FFF) << 2
        delta = start_q8[1:] - start_q8[:-1]
        delta += (delta < 0) * (360 << 8)
        reset = (w[1:] & CAPSULE_NEW_SCAN) != 0
        steep = ~reset & (delta > self._max_delta_q8)
        keep = ~(reset | steep)
        cnt.orphaned += int(np.count_nonzero(reset))
        cnt.angle_rejects += int(np.count_nonzero(steep))
        if not keep.all():
            start_q8, delta, dists, offs = (start_q8[:-1][keep], delta[keep], dists[:-1][keep],
                                            offs[:-1][keep])
        else:
            start_q8, dists, offs = start_q8[:-1], dists[:-1], offs[:-1]
        m = start_q8.shape[0]
        if m == 0:
            return DenseSamples.empty()
        # int32 is enough (raw angles stay below 2 * 360 << 16) and halves the memory traffic.
        inc_q16 = ((delta << 8) // CAPSULE_SAMPLES).astype(np.int32)
        raw_q16 = inc_q16[:, None] * _CAPSULE_I
        raw_q16 += (start_q8 << 8).astype(np.int32)[:, None]
        raw_q16 >>= 10
        angle = raw_q16.reshape(-1)
        angle[angle >= ANGLE_Q6_FULL_TURN] -= ANGLE_Q6_FULL_TURN
        prev = np.empty_like(angle)
        prev[0] = angle[0] if self._last_angle is None else self._last_angle
        prev[1:] = angle[:-1]
        start = angle < prev
        self._last_angle = int(angle[-1])
        gaps = np.diff(offs) - CAPSULE_SIZE
        cnt.dropped_bytes += int(offs[0] - self._last_end) + int(gaps.sum())
        self._last_end = int(offs[-1]) + CAPSULE_SIZE
        cnt.samples_out += angle.shape[0]
        dist = np.ascontiguousarray(dists, dtype=np.uint16).reshape(-1)
        return DenseSamples(angle, dist, start, offs)

    @staticmethod
    def _find_capsule(buf: bytes, start: int) -> int:
        """Buffer index of the first valid capsule at or after `start`, or -1."""
        n = len(buf)
        arr = np.frombuffer(buf, dtype=np.uint8)
        w = 1024
        while True:
            end = min(n, start + w)
            m = end - start - (CAPSULE_SIZE - 1)  # positions whose whole capsule is in the window
            if m <= 0:
                return -1
            b = arr[start:end]
            cand = np.flatnonzero(((b[:m] >> 4) == CAPSULE_SYNC1)
                                  & ((b[1:m + 1] >> 4) == CAPSULE_SYNC2))
            if cand.size:
                rows = arr[(start + cand)[:, None] + _CAPSULE_BYTES]
                cs = np.bitwise_xor.reduce(rows[:, 2:], axis=1)
                word = rows[:, 2].astype(np.uint16) | (rows[:, 3].astype(np.uint16) << 8)
                ok = (cs == ((rows[:, 0] & 0xF) | ((rows[:, 1] & 0xF) << 4)))
                ok &= (word & 0x7FFF) < ANGLE_Q6_FULL_TURN
                hit = np.flatnonzero(ok)
                if hit.size:
                    return start + int(cand[hit[0]])
            if end == n:
                return -1
            start += m
            w *= 4


_BLOCK_CAPSULES = 4096
_CAPSULE_I = np.arange(CAPSULE_SAMPLES, dtype=np.int32)[None, :]
_CAPSULE_BYTES = np.arange(CAPSULE_SIZE, dtype=np.int64)[None, :]


def decode_capsule_fields(raw: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Fields of aligned capsules, not interpolated: (start_q6, new_scan, dist_mm (m, 40), ok)."""
    k = len(raw) // CAPSULE_SIZE
    raw = bytes(raw[:k * CAPSULE_SIZE])
    ok, _ = _capsule_checks(raw, 0, k)
    word = np.ndarray((k,), dtype="<u2", buffer=raw, offset=2, strides=(CAPSULE_SIZE,))
    dist = np.ndarray((k, CAPSULE_SAMPLES), dtype="<u2", buffer=raw, offset=4,
                      strides=(CAPSULE_SIZE, 2))
    return (word & 0x7FFF).astype(np.int64), (word & CAPSULE_NEW_SCAN) != 0, dist.copy(), ok
