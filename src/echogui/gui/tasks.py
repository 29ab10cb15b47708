"""The work behind each page, as plain functions run by `TaskRunner` on a QThread.

No Qt here: each function receives a `TaskContext` (progress, cancel flag, data hand-off)
and calls `echogui.core` / `echogui.devices`. They can be called inline in tests.
"""

from __future__ import annotations

import logging
import threading
import time
import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from echogui.core import calibration, geometry, planning, reconstruction
from echogui.core import estimate as est
from echogui.devices import acquisition, safety
from echogui.devices import profile as profile_mod
from echogui.devices.lidar import c1 as lidar_mod
from echogui.devices.robot import ur as robot_mod
from echogui.devices.robot.serialized import SerializedRobot
from echogui.gui.session_controller import DeviceSet

log = logging.getLogger(__name__)

def _call_progress(ctx, stage: str):
    """Adapter: acquisition may report progress(k, K), progress(fraction) or progress(stage, fraction)."""

    def progress(*args, **_kw):
        if len(args) == 2 and isinstance(args[0], str):
            ctx.progress(args[0], float(args[1]))
        elif len(args) == 2:
            k, n = args
            ctx.progress(stage, float(k) / max(float(n), 1.0))
        elif len(args) == 1:
            ctx.progress(stage, float(args[0]))

    return progress


# --- Connect ------------------------------------------------------------------------------


def make_profile(settings) -> profile_mod.DeviceProfile:
    # Simulated: the world picks its loopback host; the hardware robot IP only applies to hardware.
    kw = dict(kind=settings.profile, serial_port=settings.serial_port or None,
              robot_host=settings.robot_host if settings.profile == "hardware" else None)
    if settings.phantom:
        kw["phantom"] = settings.phantom
    return profile_mod.DeviceProfile(**kw)


def safety_envelope() -> safety.SafetyEnvelope:
    """The gate for this work cell (SafetyConfig's own defaults describe another)."""
    return safety.SafetyEnvelope(safety.SafetyConfig(**planning.DEFAULT_LAYOUT.safety_hints()))


def approach_envelope(devices: DeviceSet, surface_points: np.ndarray | None):
    """The envelope for the final approach. Until the body is scanned the gate keeps the TCP
    above a conservative chest box, which the pre-contact pose (a few cm off the skin) is
    necessarily inside; once the surface is measured, that box is replaced by the measured
    surface as an obstacle (min_clearance above every scanned point) — the rest of the
    envelope (workspace, head plane, bed, speeds, joints) stays as it is."""
    if surface_points is None or len(surface_points) == 0:
        return devices.envelope
    cfg = dataclasses.replace(devices.envelope.config, body_box_min_m=None, body_box_max_m=None)
    env = safety.SafetyEnvelope(cfg)
    env.update_obstacles(np.asarray(surface_points, float))
    return env


def robot_stale_after_s(settings) -> float | None:
    """The driver's stale-state limit. On the simulated profile the world shares the host's
    cores with the app (and, in CI, with other jobs): a state gap there is the scheduler, not a
    lost cable, so the limit is wider. None: the driver's own default (hardware)."""
    value = float(settings.robot_stale_after_s)
    if value > 0:
        return value
    return 1.5 if settings.profile == "simulated" else None


def connect_devices(settings, ctx) -> DeviceSet:
    """Start the simulated world (simulated profile), open the LiDAR, connect the robot."""
    ds = DeviceSet()
    ds.profile = make_profile(settings)
    try:
        if settings.profile == "simulated":
            ctx.progress("starting the simulated world", 0.05)
            ds.world = profile_mod.start_world(ds.profile)
            port, host = ds.world.lidar_port, ds.world.robot_host
        else:
            port = settings.serial_port or lidar_mod.find_c1_port()
            host = settings.robot_host
            if not port:
                raise RuntimeError("no RPLIDAR C1 found: plug it in or set the serial port in Settings")
        ctx.check()
        ctx.progress("opening the LiDAR", 0.3)
        # The simulated C1 shares a 2-core PC with the app and the simulated controller and can
        # pause for over a second under load; the real sensor keeps the driver's 1 s bound.
        kw = {"stream_timeout_s": 3.0} if settings.profile == "simulated" else {}
        ds.lidar = lidar_mod.RPLidarC1(port, **kw)
        ds.lidar.open()
        ds.lidar_info = ds.lidar.get_info()
        ds.lidar_health = ds.lidar.get_health()
        ctx.check()
        ctx.progress("connecting the robot", 0.6)
        stale = robot_stale_after_s(settings)
        robot = robot_mod.URRobot(host) if stale is None else robot_mod.URRobot(host, stale_after_s=stale)
        ds.robot = SerializedRobot(robot)
        ds.robot.connect(timeout_s=10.0)
        ds.envelope = safety_envelope()
        ds.info = {"lidar_port": str(port), "robot_host": str(host), "lidar_info": ds.lidar_info,
                   "lidar_health": ds.lidar_health}
        ctx.progress("connected", 1.0)
        return ds
    except BaseException:
        ds.close()  # never leave a half-open world or port behind
        raise


def disconnect_devices(devices: DeviceSet, ctx) -> None:
    devices.close()


# --- Calibrate ------------------------------------------------------------------------------


def acquisition_params(settings) -> acquisition.AcquisitionParams:
    """devices.acquisition.AcquisitionParams from the operator settings (0 = its default)."""
    kw = {}
    if settings.transfer_speed_mm_s > 0:
        kw["move_speed_m_s"] = settings.transfer_speed_mm_s / 1000.0
    if settings.transfer_acc_mm_s2 > 0:
        kw["move_acc_m_s2"] = settings.transfer_acc_mm_s2 / 1000.0
    if int(settings.calibration_revolutions) > 0:
        kw["revolutions_per_pose"] = int(settings.calibration_revolutions)
    return dataclasses.replace(acquisition.AcquisitionParams(), **kw)


def _with_params(kwargs: dict, settings) -> dict:
    if settings is not None:
        kwargs["params"] = acquisition_params(settings)
    return kwargs


NEAR_BODY = ("The probe is near the patient (for instance at the pre-contact pose), where the safety envelope "
             "refuses every transfer. It has to retreat along the probe axis to a safe height first: press "
             "Start again and confirm the retreat.")
NO_SCAN_TO_RETREAT = ("The probe is near the patient and no scan of the body is loaded to check a retreat "
                      "against: move it clear on the pendant, then start again.")


def tcp_now(devices: DeviceSet | None, fallback=None) -> np.ndarray | None:
    """The robot's TCP pose from its state stream (no command is sent), else `fallback`."""
    try:
        return np.asarray(devices.robot.state().T_B_C, float)
    except Exception:
        return None if fallback is None else np.asarray(fallback, float)


def retreat_distance(devices: DeviceSet | None, T_B_C: np.ndarray | None, settings=None) -> float | None:
    """How far the probe must back out along its axis before the transfer gate accepts where it
    is: 0.0 when it is clear already, None when no retreat along the axis gets it clear."""
    if devices is None or devices.envelope is None or T_B_C is None:
        return 0.0
    params = acquisition_params(settings) if settings is not None else acquisition.AcquisitionParams()
    target = acquisition.retreat_target(devices.envelope, np.asarray(T_B_C, float), params)
    return None if target is None else target[1]


def clear_of_the_body(devices: DeviceSet, surface_points, stop: threading.Event, ctx, settings=None,
                      allow_retreat: bool = False) -> float:
    """Make sure the next transfer starts where the gate accepts the TCP. Near the body (the
    pre-contact pose) that takes a retreat along the probe axis, approved against the scanned
    surface; only with `allow_retreat` (the operator confirmed it), else a clear refusal.
    Returns the distance retreated (m)."""
    if devices.robot is None or devices.envelope is None:
        return 0.0
    params = acquisition_params(settings) if settings is not None else acquisition.AcquisitionParams()
    st = devices.robot.state()
    target = acquisition.retreat_target(devices.envelope, st.T_B_C, params)
    if target is not None and target[1] == 0.0:
        return 0.0
    if not allow_retreat:
        raise acquisition.PlanRefused(NEAR_BODY)
    if surface_points is None or len(surface_points) == 0:
        raise acquisition.PlanRefused(NO_SCAN_TO_RETREAT)
    near = approach_envelope(devices, surface_points)
    return acquisition.retreat(devices.robot, near, devices.envelope,
                               progress=lambda stage, f: ctx.progress(stage, f), stop=stop, params=params)


@dataclass
class CalibrationRun:
    result: Any
    capture: dict
    diversity: Any
    board_points_B: np.ndarray | None  # the LiDAR lines on the board, mapped with the result


def run_calibration(devices: DeviceSet, session, settings, T_B_C_now, stop: threading.Event, ctx,
                    n_poses: int = 20, retreat: bool = False, surface_points=None) -> CalibrationRun:
    if clear_of_the_body(devices, surface_points, stop, ctx, settings, allow_retreat=retreat) > 0:
        T_B_C_now = None  # the tour starts where the retreat ended
    # the simulated world says where it put the board; on hardware the work cell's layout does
    board_T_B = devices.world.board_T_B if devices.world is not None else planning.DEFAULT_LAYOUT.board_T_B
    ctx.progress("planning the poses", 0.0)
    poses = np.asarray(planning.calibration_poses(board_T_B, n=n_poses, seed=0))
    if T_B_C_now is None and devices.robot is not None:
        try:
            T_B_C_now = np.asarray(devices.robot.state().T_B_C, float)
        except Exception:
            T_B_C_now = None
    # Order only (the D-optimal set is unchanged): a short tour from where the robot is; the
    # acquisition then plans it whole, choosing the arm's configuration so no wrist re-winds.
    poses = poses[planning.calibration_tour(poses, T_B_C_now)]
    diversity = calibration.check_pose_diversity(poses)
    capture = acquisition.calibrate_capture(devices.robot, devices.lidar, devices.envelope, poses, session,
                                            _call_progress(ctx, "capturing"), stop, **_with_params({}, settings))
    ctx.progress("solving", 1.0)
    result = calibration.calibrate(capture, calibration.CalibrationParams())
    return CalibrationRun(result, capture, diversity, calibration_board_points(capture, result.T_C_L))


def workcell_layout(devices: DeviceSet | None) -> planning.WorkcellLayout:
    """The work-cell layout (bed, board, chest region); the simulated world is built on it too."""
    return planning.DEFAULT_LAYOUT


def calibration_board_points(capture: dict, T_C_L: np.ndarray, max_points: int = 6000) -> np.ndarray:
    """Each pose's in-sector returns mapped into {B}: the lines the LiDAR drew on the board."""
    angle = np.asarray(capture["angle_deg"], float)
    rng = np.asarray(capture["range_m"], float)
    idx = np.asarray(capture["pose_index"], int)
    keep = geometry.valid_return_mask(rng) & geometry.sector_mask(angle)
    p_L = geometry.polar_to_lidar_points(angle[keep], rng[keep])
    T = np.asarray(capture["tcp_poses"], float)[idx[keep]] @ np.asarray(T_C_L, float)
    p_B = np.einsum("nij,nj->ni", T[:, :3, :3], p_L) + T[:, :3, 3]
    if len(p_B) > max_points:
        p_B = p_B[np.linspace(0, len(p_B) - 1, max_points).astype(int)]
    return p_B


def load_calibration_file(path: str):
    return calibration.load_calibration(path)


# --- Sweeps --------------------------------------------------------------------------------


@dataclass
class PlannedSweeps:
    paths: list
    verdicts: list  # (ok: bool, reasons: list[str]) per path
    approved: list  # ApprovedMotion or None per path


def plan_sweeps(devices: DeviceSet, T_C_L: np.ndarray, settings, ctx) -> PlannedSweeps:
    region = planning.chest_region(workcell_layout(devices))
    paths = planning.sweep_paths(region, np.asarray(T_C_L), clearance_m=settings.clearance_mm / 1000.0,
                                 speed_m_s=settings.sweep_speed_mm_s / 1000.0)
    acc = acquisition_params(settings).sweep_acc_m_s2
    verdicts, approved = [], []
    for p in paths:
        try:
            m = devices.envelope.approve_linear(p.T_start, p.T_end, p.speed_m_s, acc)
        except safety.SafetyViolation as exc:
            verdicts.append((False, list(exc.reasons)))
            approved.append(None)
        else:
            verdicts.append((True, []))
            approved.append(m)
    return PlannedSweeps(list(paths), verdicts, approved)


@dataclass
class SweepRun:
    cloud: Any
    complete: bool
    sweeps: dict
    message: str = ""


def live_points(block, robot, T_C_L: np.ndarray, sector_deg=(135.0, 225.0)) -> np.ndarray:
    """A LiDAR block mapped into {B} for display only, with the robot poses at its timestamps
    (the reconstruction proper is done from the saved capture afterwards)."""
    angle = np.asarray(block.angle_deg, float)
    rng = np.asarray(block.range_m, float)
    t = np.asarray(block.t, float)
    keep = geometry.valid_return_mask(rng) & geometry.sector_mask(angle, *sector_deg)
    if not keep.any():
        return np.empty((0, 3))
    t_s, T_s = robot.history.window(t[keep].min() - 0.05, t[keep].max() + 0.05)
    if len(t_s) >= 2:
        T_B_C, ok = geometry.interpolate_poses(t[keep], np.asarray(t_s), np.asarray(T_s))
        T_B_C = T_B_C[ok]
        p_L = geometry.polar_to_lidar_points(angle[keep][ok], rng[keep][ok])
    else:
        T_B_C = np.asarray(robot.state().T_B_C)[None]
        p_L = geometry.polar_to_lidar_points(angle[keep], rng[keep])
        T_B_C = np.repeat(T_B_C, len(p_L), axis=0)
    T = T_B_C @ np.asarray(T_C_L, float)
    return np.einsum("nij,nj->ni", T[:, :3, :3], p_L) + T[:, :3, 3]


def run_sweeps(devices: DeviceSet, session, paths, T_C_L, stop: threading.Event, ctx,
               live_hz: float = 10.0, settings=None, retreat: bool = False, surface_points=None) -> SweepRun:
    """Retreat from near the body first if the operator confirmed it (`retreat`, with the
    scanned surface to check it against), then the sweeps, then the reconstruction."""
    clear_of_the_body(devices, surface_points, stop, ctx, settings, allow_retreat=retreat)
    pending: list = []
    last = [0.0]

    def flush():
        pts = [live_points(b, devices.robot, T_C_L) for b in pending]
        pending.clear()
        pts = [p for p in pts if len(p)]
        if pts:
            ctx.data(np.vstack(pts))

    def on_samples(block, _sweep_index):
        # Blocks arrive at LiDAR rate; the viewport wants at most ~10 updates a second.
        pending.append(block)
        now = time.monotonic()
        if now - last[0] >= 1.0 / live_hz:
            last[0] = now
            flush()

    message = ""
    try:
        _arrays, complete = acquisition.sweep_capture(devices.robot, devices.lidar, devices.envelope, paths,
                                                      session, _call_progress(ctx, "sweeping"), stop, on_samples,
                                                      **_with_params({}, settings))
    except acquisition.AcquisitionError as exc:
        # Abort, STOP, LiDAR unplugged, protective stop: keep what was captured, if anything.
        if not exc.partial:
            raise
        complete, message = False, str(exc)
        log.warning("sweeps ended early, keeping the partial capture: %s", message)
    flush()
    ctx.progress("reconstructing", 1.0)
    # Captured data is on disk before anything is computed from it (architecture rule).
    sweeps = session.load_sweeps()
    cloud = reconstruction.reconstruct(sweeps, np.asarray(T_C_L), reconstruction.ReconstructionParams())
    return SweepRun(cloud, bool(complete), sweeps, message)


def reconstruct_offline(sweeps: dict, T_C_L, ctx):
    ctx.progress("reconstructing", 0.0)
    return reconstruction.reconstruct(sweeps, T_C_L, reconstruction.ReconstructionParams())


# --- Estimate ------------------------------------------------------------------------------


def simulated_subject(settings) -> str | None:
    """The phantom the simulated world lies on the bed, None on hardware.

    The default method registers every shipped body as an atlas; on the simulated profile the
    patient *is* one of them, and leaving it in would show the operator an estimate better than
    any real patient gets (the accuracy benchmark leaves it out the same way)."""
    return make_profile(settings).subject


def estimate_params(template: str = "auto", head_axis: str = "+y", anterior_axis: str = "+z",
                    standoff_m: float | None = None, exclude_subject: str | None = None):
    params = est.EstimateParams(template=template, head_axis=head_axis, anterior_axis=anterior_axis)
    if exclude_subject:
        params = dataclasses.replace(params, registration=dataclasses.replace(
            params.registration, atlas_exclude=(exclude_subject,)))
    if standoff_m is not None:
        params = dataclasses.replace(params, probe=dataclasses.replace(params.probe, standoff_m=standoff_m))
    return params


def run_estimate(points: np.ndarray, params, ctx):

    def progress(stage, fraction):
        ctx.progress(stage, fraction)
        if ctx.cancelled:
            # estimate() has no cancel hook of its own; raising from its progress
            # callback is the one place we can stop it between stages.
            from echogui.gui.workers import Cancelled

            raise Cancelled()

    return est.estimate(np.asarray(points, float), params, progress=progress)


# --- Review & move --------------------------------------------------------------------------


def precontact_from_pose(pose: dict, standoff_m: float) -> np.ndarray:
    """Pre-contact TCP pose: the probe pose backed off along the outward normal."""
    if "precontact_pose" in pose:  # written by core.estimate
        return np.asarray(pose["precontact_pose"], float)
    T = np.array(pose["probe_pose"], dtype=float)
    n = np.asarray(pose["probe_normal"], float)
    T[:3, 3] = np.asarray(pose["probe_point_m"], float) + standoff_m * n / np.linalg.norm(n)
    return T


def move_to(devices: DeviceSet, T_target: np.ndarray, speed_m_s: float, stop: threading.Event, ctx,
            surface_points: np.ndarray | None = None, settings=None) -> bool:
    """Take the TCP to T_target by a path the gate approves segment by segment before anything
    moves (devices.acquisition.move_to_pose: up to a safe height, across, down to 10 cm before
    the target along its tool axis, in along the axis). True when arrived, False on STOP.
    Raises the acquisition's PlanRefused (nothing moved) or AcquisitionError (a robot fault)."""
    envelope = approach_envelope(devices, surface_points)
    params = acquisition_params(settings) if settings is not None else acquisition.AcquisitionParams()
    params = dataclasses.replace(params, move_speed_m_s=float(speed_m_s))
    ctx.progress("moving", 0.0)
    try:
        acquisition.move_to_pose(devices.robot, envelope, np.asarray(T_target, float),
                                 progress=lambda stage, f: ctx.progress("moving", f), stop=stop, params=params)
    except acquisition.AcquisitionAborted:
        return False
    ctx.progress("arrived", 1.0)
    return not stop.is_set()
