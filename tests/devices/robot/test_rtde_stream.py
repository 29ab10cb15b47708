"""Our RTDE state-stream client: against the simulated controller in-process (pure sockets,
no ur_rtde, so no GIL trap) and against a scripted peer that splits and mixes messages."""

import socket
import struct
import threading
import time

import numpy as np
import pytest

from echogui.devices import rtde_protocol as P
from echogui.devices.robot import rtde_stream
from echogui.devices.robot.errors import RobotConnectionError
from echogui.devices.robot.rtde_stream import STATE_VARIABLES, RTDEStateStream
from echogui.devices.sim.ur_controller import SimulatedURController

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def sim(loopback_host):
    ctrl = SimulatedURController(loopback_host).start()
    yield ctrl
    ctrl.close()


def _wait(pred, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def _collect(blocks):
    """on_samples callback gathering every delivered package as a structured row, after
    checking that the block's three views of its bytes agree."""
    def on_samples(block, t_recv):
        rows = block.rows().copy()
        assert len(rows) == len(block)
        for name in ("timestamp", "actual_TCP_pose"):
            if name in block.fields:
                np.testing.assert_array_equal(block.column(name), rows[name])
        flat = np.hstack([np.ravel(rows[-1][name]) for name in rows.dtype.names]).astype(float)
        np.testing.assert_array_equal(np.array(block.values(-1), float), flat)
        blocks.append((rows, t_recv))
    return on_samples


def _rows(blocks):
    return np.concatenate([b for b, _ in blocks]) if blocks else np.array([])


@pytest.mark.parametrize("batch", [1, 8])
def test_every_package_decoded_in_order(sim, batch):
    blocks = []
    s = RTDEStateStream(sim.host, on_samples=_collect(blocks), batch=batch)
    s.connect(5.0)
    try:
        _wait(lambda: sum(len(b) for b, _ in blocks) >= 300)
    finally:
        s.close()
    got = _rows(blocks)
    ts = got["timestamp"]
    assert np.all(np.diff(ts) > 0) and s.skipped == 0 and s.packages == len(got)
    # The controller streams each tick it records: the ticks we decoded are exactly the ones
    # it recorded over that span (gaps only where the simulator itself skipped ticks).
    th, _ = sim.history.window(ts[0] + sim.history.offset - 1e-4, ts[-1] + sim.history.offset + 1e-4)
    sent = np.round((th - sim.history.offset) / sim.dt).astype(int)
    np.testing.assert_array_equal(np.round(ts / sim.dt).astype(int), sent)
    last = got[-1]
    assert last["robot_mode"] == 7 and last["safety_mode"] == 1 and last["speed_scaling"] == 1.0
    np.testing.assert_allclose(last["actual_TCP_pose"], sim._pose, atol=1e-12)
    np.testing.assert_allclose(last["actual_q"], sim.q(), atol=1e-12)
    assert s.types[STATE_VARIABLES.index("safety_status_bits")] == "UINT32"
    assert got["actual_q"].shape == (len(got), 6)
    assert not s.connected
    # Batching: the kernel wakes the reader once per `batch` packages (fewer when a starved
    # simulator leaves a batch incomplete for two batch periods), not once per package.
    sizes = np.array([len(b) for b, _ in blocks])
    if batch == 1:
        assert np.median(sizes) == 1, np.bincount(sizes)
    else:
        assert sizes.mean() >= 3 and sizes.max() >= batch, np.bincount(sizes)


def test_lowering_the_batch_takes_effect_at_once(sim, monkeypatch):
    """A reader waiting for 200 packages (0.4 s) delivers within a few ticks of set_batch(1),
    not when the batch is complete."""
    monkeypatch.setattr(rtde_stream, "_IDLE_WAKE_S", 2.0)  # so only the batch or set_batch can wake it
    blocks = []
    s = RTDEStateStream(sim.host, on_samples=_collect(blocks), batch=200, stale_after_s=5.0)
    s.connect(5.0)
    try:
        # one wake for the whole batch (fewer if the simulator skipped ticks); the connection's
        # first read may hand over a short block of what had already arrived (seen under load)
        _wait(lambda: sum(len(b) for b, _ in blocks) >= 150)
        assert max(len(b) for b, _ in blocks) >= 150, [len(b) for b, _ in blocks]
        time.sleep(0.05)  # now well inside the next 200-package wait
        n0 = len(blocks)
        t_set = time.monotonic()
        s.set_batch(1)
        _wait(lambda: len(blocks) > n0, 2.0)
        lag = blocks[n0][1] - t_set
        assert lag < 0.1, f"{lag * 1000:.0f} ms"  # not the ~0.35 s left of the batch
        _wait(lambda: len(blocks) > n0 + 20, 2.0)
        assert np.median([len(b) for b, _ in blocks[n0 + 1:]]) <= 2
    finally:
        s.close()


def test_unknown_variable_refused_with_its_name(sim):
    s = RTDEStateStream(sim.host, ("timestamp", "no_such_output"))
    with pytest.raises(RobotConnectionError, match="no_such_output"):
        s.connect(5.0)


def test_closed_and_silent_peer_reported(sim):
    lost = []
    s = RTDEStateStream(sim.host, on_lost=lambda why: lost.append((time.monotonic(), why)), stale_after_s=0.2)
    s.connect(5.0)
    _wait(lambda: s.packages > 10)
    sim.drop_connections("silent")
    t0 = time.monotonic()
    _wait(lambda: lost)
    assert "no state package" in lost[0][1] and lost[0][0] - t0 < 0.2 + 0.15
    sim.clear_faults()
    lost.clear()
    s = RTDEStateStream(sim.host, on_lost=lambda why: lost.append(why))
    s.connect(5.0)
    _wait(lambda: s.packages > 10)
    sim.drop_connections("close")
    _wait(lambda: lost, 2.0)
    assert not s.connected
    s.close()


class _ScriptedPeer:
    """Answers the handshake, then sends what the test scripted, in the chunks it chose."""

    def __init__(self, host, types, chunks_after_start):
        self.host = host
        self.lsock = socket.create_server((self.host, 30004))
        self.types, self.chunks = types, chunks_after_start
        self.requests = []
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self):
        conn, _ = self.lsock.accept()
        with conn:
            buf = b""
            while len(self.requests) < 3:
                buf += conn.recv(4096)
                while len(buf) >= 3 and len(buf) >= P.HEADER.unpack_from(buf)[0]:
                    size, mtype = P.HEADER.unpack_from(buf)
                    self.requests.append((mtype, buf[3:size]))
                    buf = buf[size:]
                    if mtype == P.REQUEST_PROTOCOL_VERSION:
                        conn.sendall(P.pack(mtype, b"\x01"))
                    elif mtype == P.CONTROL_PACKAGE_SETUP_OUTPUTS:
                        conn.sendall(P.pack(P.TEXT_MESSAGE, b"hello") + P.pack(mtype, b"\x01" + self.types.encode()))
                    elif mtype == P.CONTROL_PACKAGE_START:
                        conn.sendall(P.pack(mtype, b"\x01") + self.chunks[0])  # data right behind the reply
            for c in self.chunks[1:]:
                conn.sendall(c)
                time.sleep(0.005)
        self.lsock.close()


@pytest.mark.parametrize("batch", [1, 4])
def test_reassembles_split_and_mixed_messages(loopback_host, batch):
    rec = struct.Struct(">Bdi")
    pkg = [P.pack(P.DATA_PACKAGE, rec.pack(1, 0.002 * i, i)) for i in range(6)]
    other_recipe = P.pack(P.DATA_PACKAGE, rec.pack(2, 9.0, 9))
    stream = pkg[0] + pkg[1] + other_recipe + pkg[2] + P.pack(P.TEXT_MESSAGE, b"warning: x") + pkg[3] + pkg[4] + pkg[5]
    cut = [0, len(pkg[0]) + 1, len(pkg[0]) + 2, 40, 41, 60, len(stream) - 3, len(stream)]
    chunks = [stream[a:b] for a, b in zip(cut[:-1], cut[1:])]
    peer = _ScriptedPeer(loopback_host, "DOUBLE,INT32", chunks)
    blocks, lost = [], []
    s = RTDEStateStream(peer.host, ("timestamp", "robot_mode"), frequency_hz=125.0,
                        on_samples=_collect(blocks), on_lost=lost.append, batch=batch)
    s.connect(5.0)
    _wait(lambda: lost)
    got = _rows(blocks)
    assert [(float(r["timestamp"]), int(r["robot_mode"])) for r in got] == [(0.002 * i, i) for i in range(6)]
    assert s.skipped == 1 and s.last_text == "warning: x"
    assert "closed" in lost[0]
    v, o, st = peer.requests
    assert v == (P.REQUEST_PROTOCOL_VERSION, b"\x00\x02")
    assert struct.unpack(">d", o[1][:8])[0] == 125.0 and o[1][8:] == b"timestamp,robot_mode"
    assert st == (P.CONTROL_PACKAGE_START, b"")
    s.close()
