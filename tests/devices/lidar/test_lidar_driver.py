"""RPLidarC1 against the emulated C1 on a real pseudo-terminal (real pyserial, no mocks)."""

import time

import numpy as np
import pytest

from echogui.devices.lidar import protocol as P
from echogui.devices.lidar.c1 import RPLidarC1, SampleBlock
from echogui.devices.lidar.errors import (LidarDisconnected, LidarHealthError, LidarPortNotFound,
                                          LidarProtocolError, LidarStateError, LidarStreamStopped,
                                          LidarTimeout)
from echogui.devices.lidar.ports import find_c1_port, find_c1_ports
from echogui.devices.sim.c1_emulator import C1_INFO, C1_SCAN_MODES, C1Emulator, IndexedSource


def collect(dev, seconds, min_samples=0, cap_s=6.0):
    """Read for `seconds`, and on until `min_samples` have come (at most `cap_s`).

    Counting samples rather than trusting a time window keeps the tests honest on a loaded
    2-core machine, where the emulator can pause for a few hundred milliseconds.
    """
    blocks, n, t0 = [], 0, time.monotonic()
    while True:
        elapsed = time.monotonic() - t0
        if (elapsed >= seconds and n >= min_samples) or elapsed >= cap_s:
            break
        b = dev.read(0.3)
        if b is not None:
            blocks.append(b)
            n += len(b)
    return SampleBlock.concat(blocks) if blocks else None


def collect_after_garbage(dev, dropped_at_least, n_samples, cap_s=6.0):
    """Samples decoded once the driver has dropped `dropped_at_least` bytes (the garbage)."""
    blocks, n, t0 = [], 0, time.monotonic()
    while n < n_samples and time.monotonic() - t0 < cap_s:
        b = dev.read(0.3)
        if b is not None and dev.stats().dropped_bytes >= dropped_at_least:
            blocks.append(b)
            n += len(b)
    return SampleBlock.concat(blocks) if blocks else None


def test_requests(lidar):
    info = lidar.get_info()
    assert info.model == 0x41 and info.firmware == "1.02" and info.serial == C1_INFO.serial
    assert lidar.get_health() == P.Health(0, 0)
    assert lidar.get_samplerate() == P.SampleRate(200, 200)
    conf = lidar.get_lidar_conf()
    assert conf.mode_count == 2 and conf.typical_mode == 1  # DenseBoost, as a real C1 reports
    got = [(m.id, m.name, m.us_per_sample, m.max_distance_m, m.answer_type) for m in conf.modes]
    assert got == [(0, "Standard", 200.0, 16.0, 0x81), (1, "DenseBoost", 200.0, 40.0, 0x85)]


def test_health_error_code_little_endian_and_refused_scan(lidar, emulator):
    emulator.set_health(P.HEALTH_ERROR, 0x1234)
    h = lidar.get_health()
    assert h.status == 2 and h.error_code == 0x1234
    with pytest.raises(LidarHealthError, match="0x1234"):
        lidar.start_scan()
    assert not lidar.scanning


def test_scan_revolutions_timestamps_counters_stop_reset(lidar, emulator):
    t_before = time.monotonic()
    lidar.start_scan()
    with pytest.raises(LidarStateError):
        lidar.get_info()  # the port belongs to the reader while scanning
    b = collect(lidar, 1.0, min_samples=3000)
    st = lidar.stats()
    lidar.stop_scan()
    assert b is not None and len(b) > 2500  # ~0.7 s of 5 kHz after the 0.3 s spin-up
    assert np.all(np.diff(b.t) > 0)
    assert t_before < b.t[0] and b.t[-1] < time.monotonic()
    starts = b.t[b.start_flag]
    assert starts.size >= 3  # >= 2 complete revolutions
    assert np.allclose(np.diff(starts), 0.1, atol=0.005)  # 10 Hz
    assert np.all((b.angle_deg >= 0) & (b.angle_deg < 360))
    valid = b.range_m > 0
    assert 0.9 < valid.mean() < 1.0 and np.all(np.abs(b.range_m[valid] - 1.5) < 0.05)
    assert st.revolutions >= 2 and 590 < st.rpm < 610
    assert 4500 < st.samples_per_s < 5500 and st.dropped_bytes == 0 and st.bad_nodes == 0
    # stopped: the emulator is idle and requests work again
    time.sleep(0.05)
    assert not emulator.scanning
    assert lidar.get_health().status == 0
    banner = lidar.reset()
    assert "RP LIDAR" in banner
    assert lidar.get_info().model == 0x41
    cmds = [c for _, c, _ in emulator.requests]
    assert P.Cmd.SCAN in cmds and P.Cmd.STOP in cmds and cmds[-2] == P.Cmd.RESET


def test_samples_wait_for_a_slow_spinup(tmp_path):
    with C1Emulator(spinup_s=1.2, seed=2) as emu, RPLidarC1(emu.port, stream_timeout_s=0.3) as dev:
        dev.start_scan()
        t0 = time.monotonic()
        b = None
        while b is None and time.monotonic() - t0 < 3:
            b = dev.read(0.2)  # no error although nothing comes for 1.2 s > stream_timeout_s
        assert b is not None and time.monotonic() - t0 > 1.0


def test_unplug_mid_scan_raises_from_read_quickly(lidar, emulator):
    lidar.start_scan()
    assert collect(lidar, 0.5) is not None
    emulator.unplug()
    t0 = time.monotonic()
    with pytest.raises(LidarDisconnected, match="check the USB cable"):
        while time.monotonic() - t0 < 3:
            lidar.read(0.2)
    assert time.monotonic() - t0 < 1.0
    assert "read failed" in lidar.stats().error


def test_requests_to_an_unplugged_lidar_raise_disconnected(lidar, emulator):
    # The fault campaign's finding: pyserial's flush raises termios.error (not an OSError) on a
    # port that is gone, which reached the operator as "(5, 'Input/output error')".
    emulator.unplug()
    time.sleep(0.05)
    with pytest.raises(LidarDisconnected, match="LiDAR still connected"):
        lidar.start_scan()
    with pytest.raises(LidarDisconnected):
        lidar.get_health()
    assert not lidar.scanning


def test_garbage_in_stream_is_resynchronised_and_counted(lidar, emulator):
    lidar.start_scan()
    assert collect(lidar, 0.5) is not None
    emulator.inject_garbage(100_000)
    late = collect_after_garbage(lidar, 90_000, 1500)
    st = lidar.stats()
    assert st.dropped_bytes >= 90_000 and st.resyncs >= 1
    assert late is not None and len(late) >= 1500  # samples keep coming after the garbage
    valid = late.range_m > 0
    assert np.all(np.abs(late.range_m[valid] - 1.5) < 0.05)


def test_garbage_ratio_stream(emulator):
    emulator.garbage_ratio = 0.001
    with RPLidarC1(emulator.path) as dev:
        dev.start_scan()
        b = collect(dev, 1.2, min_samples=4500)
        st = dev.stats()
    assert st.resyncs > 3 and len(b) > 4000
    valid = b.range_m > 0
    wrong = np.abs(b.range_m[valid] - 1.5) > 0.05
    assert wrong.mean() < 0.003


def test_motor_stall_raises_stream_stopped(lidar, emulator):
    lidar.start_scan()
    assert collect(lidar, 0.5) is not None
    emulator.stall_motor()
    t0 = time.monotonic()
    with pytest.raises(LidarStreamStopped, match="stopped"):
        while time.monotonic() - t0 < 3:
            lidar.read(0.2)
    assert time.monotonic() - t0 < 1.5
    lidar.stop_scan()


def test_missing_port_is_a_clear_error(tmp_path):
    with pytest.raises(LidarPortNotFound, match="no such serial port"):
        RPLidarC1(str(tmp_path / "ttyUSB9")).open()


def test_no_answer_times_out(tmp_path):
    import os
    import tty
    master, slave = os.openpty()  # a port where nothing answers
    tty.setraw(slave)
    try:
        with RPLidarC1(os.ttyname(slave), timeout_s=0.3) as dev:
            t0 = time.monotonic()
            with pytest.raises(LidarTimeout, match="no answer to GET_INFO"):
                dev.get_info()
            assert 0.25 < time.monotonic() - t0 < 1.0
    finally:
        os.close(master)
        os.close(slave)


def test_read_without_scan_is_an_error(lidar):
    with pytest.raises(LidarStateError):
        lidar.read(0.1)


def test_port_detection_filters_cp210x():
    from serial.tools.list_ports_common import ListPortInfo
    a = ListPortInfo("/dev/ttyUSB1")
    a.vid, a.pid = 0x10C4, 0xEA60
    b = ListPortInfo("/dev/ttyACM0")
    b.vid, b.pid = 0x2341, 0x0043
    assert find_c1_ports([b, a]) == ["/dev/ttyUSB1"]
    assert find_c1_port([b, a]) == "/dev/ttyUSB1"
    with pytest.raises(LidarPortNotFound, match="10c4:ea60.*ttyACM0"):
        find_c1_port([b])


# --- dense capsules ------------------------------------------------------------------------------

def test_dense_scan_revolutions_timestamps_then_standard_again(lidar, emulator):
    t_before = time.monotonic()
    lidar.start_scan(mode="dense")
    assert emulator.scan_kind == "dense" and lidar.scan_mode == "dense"
    b = collect(lidar, 1.0, min_samples=3000)
    st = lidar.stats()
    lidar.stop_scan()
    assert (P.Cmd.EXPRESS_SCAN, P.encode_express_request(1)) in [
        (c, p) for _, c, p in emulator.requests]
    assert b is not None and len(b) > 2500 and len(b) % 40 == 0  # whole capsules
    assert np.all(np.diff(b.t) > 0) and t_before < b.t[0] and b.t[-1] < time.monotonic()
    starts = np.flatnonzero(b.start_flag)
    assert starts.size >= 3  # >= 2 complete revolutions ...
    assert np.all(np.abs(np.diff(starts) - 500) <= 1)  # ... of ~500 samples (5 kHz at 10 Hz)
    assert np.allclose(np.diff(b.t[starts]), 0.1, atol=0.005)
    assert np.all((b.angle_deg >= 0) & (b.angle_deg < 360))
    assert np.all(np.diff(b.angle_deg)[~b.start_flag[1:]] > 0)
    valid = b.range_m > 0
    assert 0.9 < valid.mean() < 1.0 and np.all(np.abs(b.range_m[valid] - 1.5) < 0.05)
    assert np.array_equal(b.quality, np.where(valid, P.DENSE_QUALITY, 0))
    assert st.scan_mode == "dense" and st.revolutions >= 2 and 590 < st.rpm < 610
    assert 4500 < st.samples_per_s < 5500
    assert (st.dropped_bytes, st.bad_capsules, st.dropped_capsules, st.resyncs) == (0, 0, 0, 0)
    # the default is still the standard scan
    time.sleep(0.05)
    lidar.start_scan()
    assert emulator.scan_kind == "standard" and lidar.scan_mode == "standard"
    assert collect(lidar, 0.5) is not None and lidar.stats().scan_mode == "standard"
    lidar.stop_scan()


class RecordingSource(IndexedSource):
    """IndexedSource that remembers when (host monotonic) each sample was measured."""

    def __init__(self):
        super().__init__(500)
        self.t = []

    def __call__(self, t_emit):
        self.t.append(np.array(t_emit, dtype=float))
        return super().__call__(t_emit)


@pytest.mark.parametrize("mode", ["standard", "dense"])
def test_timestamps_follow_the_measurement_times(mode):
    src = RecordingSource()
    with C1Emulator(sample_source=src, spinup_s=0.2) as emu, RPLidarC1(emu.port) as dev:
        dev.start_scan(mode=mode)
        b = collect(dev, 1.5)
        dev.stop_scan()
    truth = np.concatenate(src.t)
    # IndexedSource: sample index from angle and range (every 37th has no range)
    j = np.rint(b.angle_deg / 0.72).astype(int) % 500
    k = np.rint((b.range_m - 0.5 - 0.00025 * j) / 0.010).astype(int)
    idx = (k * 500 + j)[b.range_m > 0]
    err = b.t[b.range_m > 0] - truth[idx]
    late = b.t[b.range_m > 0] > b.t[0] + 0.5  # once the epoch has seen some arrivals
    # the model subtracts the SDK's latency (~2 ms dense, ~0.4 ms standard) the emulator lacks;
    # scheduling delays only make arrivals later, and the minimum over 1 s removes them
    assert np.all(np.diff(b.t) > 0)
    assert abs(np.median(err[late])) < 0.004
    assert np.percentile(np.abs(err[late]), 99) < 0.006


def test_typical_mode_follows_the_device(tmp_path):
    with C1Emulator(typical_mode=0, spinup_s=0.1) as emu, RPLidarC1(emu.port) as dev:
        dev.start_scan(mode="typical")
        assert emu.scan_kind == "standard" and dev.scan_mode == "standard"
        assert collect(dev, 0.4) is not None
        dev.stop_scan()
        assert P.Cmd.SCAN in [c for _, c, _ in emu.requests]
    with C1Emulator(spinup_s=0.1) as emu, RPLidarC1(emu.port) as dev:  # DenseBoost typical
        dev.start_scan(mode="typical")
        assert emu.scan_kind == "dense"
        dev.stop_scan()
        dev.start_scan(mode=0)  # a scan-mode id
        assert emu.scan_kind == "standard"
        dev.stop_scan()


def test_dense_mode_refused_clearly_when_the_device_has_none(tmp_path):
    with C1Emulator(scan_modes=C1_SCAN_MODES[:1], typical_mode=0) as emu, \
            RPLidarC1(emu.port, timeout_s=0.3) as dev:
        with pytest.raises(LidarProtocolError, match="no dense-capsule scan mode.*Standard"):
            dev.start_scan(mode="dense")
        with pytest.raises(LidarProtocolError, match="no scan mode 3"):
            dev.start_scan(mode=3)
        with pytest.raises(ValueError, match="use 'standard'"):
            dev.start_scan(mode="boost")
        assert not dev.scanning and not emu.scanning


def test_garbage_in_dense_stream_is_resynchronised_and_counted(lidar, emulator):
    lidar.start_scan(mode="dense")
    assert collect(lidar, 0.5) is not None
    emulator.inject_garbage(100_000)
    late = collect_after_garbage(lidar, 90_000, 1500)
    st = lidar.stats()
    lidar.stop_scan()
    assert st.dropped_bytes >= 90_000 and st.resyncs >= 1 and st.bad_capsules >= 1
    assert late is not None and len(late) >= 1500  # samples keep coming after the garbage
    valid = late.range_m > 0
    assert np.all(np.abs(late.range_m[valid] - 1.5) < 0.05)


def test_garbage_ratio_dense_stream(emulator):
    emulator.garbage_ratio = 0.001
    with RPLidarC1(emulator.path) as dev:
        dev.start_scan(mode="dense")
        b = collect(dev, 1.2, min_samples=3500)
        st = dev.stats()
    # ~8 % of capsules get a byte inserted; each costs itself and its predecessor
    assert st.resyncs > 3 and st.checksum_errors + st.bad_capsules > 3 and len(b) > 3000
    assert st.dropped_capsules > 0 and st.bad_nodes == st.bad_capsules + st.dropped_capsules
    valid = b.range_m > 0
    assert np.all(np.abs(b.range_m[valid] - 1.5) < 0.05)  # nothing wrong gets through
