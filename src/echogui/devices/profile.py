"""Which devices the app talks to: the simulated world or the hardware, chosen by configuration.

Either way the app then opens the LiDAR on `WorldHandle.lidar_port` with the real pyserial
driver and the robot on `WorldHandle.robot_host` with the real ur_rtde clients; only where
those endpoints come from differs. For the simulated profile, `start_world` spawns
`python -m echogui.devices.sim` as a child process (it must be a separate process: ur_rtde's
constructors hold the GIL while connecting), waits for its JSON ready line, and stops it on
`stop()` or at interpreter exit. The child also exits when this process dies, because it
is started with --exit-on-stdin-eof and its stdin is a pipe from here.
"""

from __future__ import annotations

import atexit
import collections
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

# The body the simulated world lies on the bed when the profile names none: one no template
# was built from (devices.sim.scene's default too).
DEFAULT_SUBJECT = "male_stocky"


@dataclass(frozen=True)
class DeviceProfile:
    kind: str = "simulated"              # 'simulated' | 'hardware'
    serial_port: str | None = None       # hardware: None = auto-detect the CP210x
    robot_host: str | None = None        # simulated: default 127.0.0.1
    phantom: str | None = None           # simulated: None = the world's default subject
    seed: int = 0
    lidar_link: str | None = None        # simulated: where to symlink the pty (None = temp path)
    patient_shift_m: tuple = (0.0, 0.0)
    patient_yaw_deg: float = 0.0
    # simulated: a widened patient (devices.sim.patient.PatientSpec) for the world to hold;
    # its placement wins over patient_shift_m / patient_yaw_deg unless those are set
    patient: object = None

    def __post_init__(self):
        if self.kind not in ("simulated", "hardware"):
            raise ValueError(f"profile kind must be 'simulated' or 'hardware', not {self.kind!r}")

    @property
    def subject(self) -> str | None:
        """The phantom the simulated world lies on the bed; None on hardware (a real patient)."""
        if self.kind != "simulated":
            return None
        if self.patient is not None:
            return self.patient.body
        return self.phantom or DEFAULT_SUBJECT


class WorldStartError(RuntimeError):
    """The simulated world did not come up; the message carries its last stderr line."""


@dataclass
class WorldHandle:
    lidar_port: str | None
    robot_host: str
    board_T_B: np.ndarray
    info: dict = field(default_factory=dict)
    process: subprocess.Popen | None = None
    _replies: "queue.Queue[str] | None" = field(default=None, repr=False)
    _stderr: collections.deque = field(default_factory=lambda: collections.deque(maxlen=20), repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    @property
    def simulated(self) -> bool:
        return self.process is not None

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def command(self, line: str, timeout_s: float = 5.0) -> str:
        """Send a fault-injection line to the world (see devices.sim.world) and return its
        one-line reply."""
        if not self.alive():
            raise RuntimeError("the simulated world is not running")
        with self._lock:
            while not self._replies.empty():  # replies nobody waited for
                self._replies.get_nowait()
            self.process.stdin.write(line.strip() + "\n")
            self.process.stdin.flush()
            try:
                return self._replies.get(timeout=timeout_s)
            except queue.Empty:
                raise TimeoutError(f"no reply from the simulated world to {line!r}") from None

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """SIGTERM, wait, then SIGKILL. Returns the exit status (None for hardware)."""
        p = self.process
        if p is None:
            return None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout_s)
        for s in (p.stdin, p.stdout, p.stderr):
            try:
                if s is not None:
                    s.close()
            except OSError:
                pass
        try:
            atexit.unregister(self.stop)
        except Exception:
            pass
        return p.returncode

    def stderr_tail(self) -> list[str]:
        return list(self._stderr)


def _pump(stream, sink) -> None:
    for line in iter(stream.readline, ""):
        sink(line.rstrip("\n"))


def start_world(profile: DeviceProfile = DeviceProfile(), timeout_s: float = 30.0) -> WorldHandle:
    """Start (simulated) or describe (hardware) the devices of a profile."""
    from echogui.core.planning import DEFAULT_LAYOUT

    if profile.kind == "hardware":
        return WorldHandle(lidar_port=profile.serial_port, robot_host=profile.robot_host or "192.168.1.10",
                           board_T_B=DEFAULT_LAYOUT.board_T_B.copy(), info={"kind": "hardware"})
    # ECHOGUI_SIM_HOST moves the simulated controller to another loopback address (the UR
    # ports are fixed, so parallel worlds - tests, a second app - need distinct addresses).
    host = profile.robot_host or os.environ.get("ECHOGUI_SIM_HOST") or "127.0.0.1"
    cmd = [sys.executable, "-m", "echogui.devices.sim", "--robot-host", host, "--seed", str(profile.seed),
           "--exit-on-stdin-eof"]
    if profile.patient is None or tuple(profile.patient_shift_m) != (0.0, 0.0) or profile.patient_yaw_deg != 0.0:
        cmd += ["--patient-shift-m", *map(str, profile.patient_shift_m), "--patient-yaw-deg", str(profile.patient_yaw_deg)]
    if profile.patient is not None:
        cmd += ["--patient-json", json.dumps(profile.patient.to_json())]
    if profile.phantom:
        cmd += ["--phantom", profile.phantom]
    if profile.lidar_link:
        cmd += ["--lidar-link", profile.lidar_link]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, bufsize=1, env=env, start_new_session=True)
    lines: "queue.Queue[str]" = queue.Queue()
    handle = WorldHandle(lidar_port=None, robot_host=host, board_T_B=DEFAULT_LAYOUT.board_T_B.copy(),
                         process=p, _replies=lines)
    threading.Thread(target=_pump, args=(p.stdout, lines.put), name="sim-stdout", daemon=True).start()
    threading.Thread(target=_pump, args=(p.stderr, handle._stderr.append), name="sim-stderr", daemon=True).start()
    atexit.register(handle.stop)
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        try:
            line = lines.get(timeout=max(0.05, min(left, 0.2)))
        except queue.Empty:
            line = None
        if line is not None:
            try:
                info = json.loads(line)
            except json.JSONDecodeError:
                continue  # anything printed before the ready line
            if isinstance(info, dict) and info.get("ready"):
                break
        if p.poll() is not None:
            time.sleep(0.1)  # let the stderr pump catch the last line
            tail = handle.stderr_tail()
            handle.stop()
            raise WorldStartError(f"the simulated world exited with status {p.returncode}"
                                  + (f": {tail[-1]}" if tail else ""))
        if left <= 0:
            handle.stop()
            raise WorldStartError(f"the simulated world did not report ready within {timeout_s:.0f} s")
    handle.lidar_port = info["lidar_port"]
    handle.robot_host = info["robot_host"]
    handle.board_T_B = np.asarray(info["board_T_B"], dtype=float)
    handle.info = info
    return handle
