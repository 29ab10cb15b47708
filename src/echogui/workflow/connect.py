"""Connect: the devices of a profile, opened and checked, as one typed `DeviceSet`."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from echogui.core.planning import DEFAULT_LAYOUT, WorkcellLayout
from echogui.devices.interfaces import Lidar, Robot
from echogui.devices.lidar.c1 import RPLidarC1
from echogui.devices.lidar.ports import find_c1_port
from echogui.devices.lidar.samples import LidarHealth, LidarInfo
from echogui.devices.profile import DeviceProfile, WorldHandle, start_world
from echogui.devices.robot.serialized import SerializedRobot
from echogui.devices.robot.ur import URRobot
from echogui.devices.safety import SafetyConfig, SafetyEnvelope
from echogui.workflow.control import Progress, StopToken, no_progress, raise_if_stopped

log = logging.getLogger(__name__)

# On the simulated profile the world shares the host's cores with the app (and, in CI, with
# other jobs): a gap in its streams there is the scheduler, not a lost cable, so the limits
# are wider than the drivers' hardware defaults (robot state 0.4 s, LiDAR stream 1 s).
SIMULATED_ROBOT_STALE_AFTER_S = 1.5
SIMULATED_LIDAR_STREAM_TIMEOUT_S = 3.0


@dataclass
class DeviceSet:
    """What Connect produced; `close()` releases all of it."""

    profile: DeviceProfile
    world: WorldHandle  # the simulated world's process, or the hardware's endpoints
    lidar: Lidar
    lidar_port: str
    lidar_info: LidarInfo
    lidar_health: LidarHealth
    robot: Robot
    envelope: SafetyEnvelope  # the gate for the work cell (no scanned body yet)
    layout: WorkcellLayout = field(default=DEFAULT_LAYOUT)

    def close(self) -> None:
        """Blocking teardown; run from a worker or at exit."""
        _close(self.robot, self.lidar, self.world)

    def lidar_text(self) -> str:
        """The LiDAR as Connect found it: port, identity, health."""
        info, health = self.lidar_info, self.lidar_health
        return (f"{self.lidar_port} — model {info.model}, firmware {info.firmware}, hardware {info.hardware}, "
                f"serial {info.serial_hex}; health {health.status_name}"
                + (f" (error code {health.error_code})" if health.error_code else ""))


def _close(robot: Robot | None, lidar: Lidar | None, world: WorldHandle | None) -> None:
    for what, fn in (("robot", robot and robot.disconnect), ("lidar", lidar and lidar.close),
                     ("world", world and world.stop)):
        if not fn:
            continue
        try:
            fn()
        except Exception:
            log.exception("closing the %s failed", what)


def workcell_envelope(layout: WorkcellLayout = DEFAULT_LAYOUT) -> SafetyEnvelope:
    """The gate for this work cell (SafetyConfig's own defaults describe another)."""
    return SafetyEnvelope(SafetyConfig(**layout.safety_hints()))


def connect(profile: DeviceProfile, *, robot_stale_after_s: float | None = None,
            progress: Progress = no_progress, stop: StopToken | None = None) -> DeviceSet:
    """Start the simulated world (simulated profile), open the LiDAR, connect the robot.

    `robot_stale_after_s`: robot state older than this counts as a lost connection (None: the
    profile's default). A failure part-way closes what was opened (never a half-open world or
    port left behind) and raises; `stop` raises `Stopped` between the pieces."""
    world = lidar = robot = None
    simulated = profile.kind == "simulated"
    try:
        if simulated:
            progress("starting the simulated world", 0.05)
        world = start_world(profile)
        port = world.lidar_port or find_c1_port()
        if not port:
            raise RuntimeError("no RPLIDAR C1 found: plug it in or set the serial port in Settings")
        raise_if_stopped(stop)
        progress("opening the LiDAR", 0.3)
        lidar = RPLidarC1(port, stream_timeout_s=SIMULATED_LIDAR_STREAM_TIMEOUT_S) if simulated else RPLidarC1(port)
        lidar.open()
        info, health = lidar.get_info(), lidar.get_health()
        raise_if_stopped(stop)
        progress("connecting the robot", 0.6)
        stale = robot_stale_after_s or (SIMULATED_ROBOT_STALE_AFTER_S if simulated else None)
        driver = URRobot(world.robot_host) if stale is None else URRobot(world.robot_host, stale_after_s=stale)
        robot = SerializedRobot(driver)
        robot.connect(timeout_s=10.0)
        devices = DeviceSet(profile, world, lidar, str(port), info, health, robot, workcell_envelope())
        progress("connected", 1.0)
        return devices
    except BaseException:
        _close(robot, lidar, world)
        raise
