"""Sweeps: plan the two linear sweeps and have the gate judge them, capture them (saved as they
happen, live points on the way), reconstruct the raw cloud from what was saved."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from echogui.core import planning, shape_model
from echogui.core.reconstruction import RawCloud, ReconstructionParams, reconstruct
from echogui.core.session import Session
from echogui.core.sweep_capture import SweepCapture
from echogui.devices.acquisition import AcquisitionError, AcquisitionParams
from echogui.devices.capture import sweep_capture
from echogui.devices.interfaces import Robot
from echogui.devices.lidar.samples import SampleBlock
from echogui.devices.safety import ApprovedMotion, SafetyViolation
from echogui.workflow.connect import DeviceSet
from echogui.workflow.control import Progress, StopToken, no_progress
from echogui.workflow.move import clear_of_the_body
from echogui.workflow.preview import reusable

log = logging.getLogger(__name__)


@dataclass
class PlannedSweeps:
    paths: list[planning.SweepPath]
    verdicts: list[tuple[bool, list[str]]]  # (approved, the gate's reasons if not) per path
    approved: list[ApprovedMotion | None]
    chest: "FoundChest | None" = None  # the chest they were planned over (None: the layout's envelope)

    @property
    def all_approved(self) -> bool:
        return all(ok for ok, _ in self.verdicts)


    def summary_lines(self, preview=None) -> list[str]:
        """Each sweep's length, speed and the gate's verdict; with the `MotionPreview` of the
        transfers (workflow.preview.preview_sweeps), a refused transfer and the whole plan."""
        lines = []
        for i, (path, (ok, reasons)) in enumerate(zip(self.paths, self.verdicts)):
            a, b = np.asarray(path.T_start)[:3, 3], np.asarray(path.T_end)[:3, 3]
            length = 1000.0 * np.linalg.norm(b - a)
            text = "approved" if ok else "REFUSED: " + "; ".join(reasons)
            lines.append(f"Sweep {i + 1}: {length:.0f} mm at {1000 * path.speed_m_s:.0f} mm/s — {text}")
        if preview is None:
            return lines
        lines += [f"REFUSED: {r}" for r in preview.reasons if r.startswith("the move to")]
        if preview.motions and preview.approved:
            lines.append(f"With the transfers: {len(preview.motions)} motions, about {preview.duration_s:.0f} s, "
                         "all inside the safety envelope (green in the 3D view)")
        return lines

    def ends(self) -> list[tuple[np.ndarray, np.ndarray, bool]]:
        """(start, end, approved) of each sweep's probe tip, as the view draws them."""
        return [(np.asarray(p.T_start)[:3, 3], np.asarray(p.T_end)[:3, 3], ok)
                for p, (ok, _) in zip(self.paths, self.verdicts)]


@dataclass
class SweepRun:
    cloud: RawCloud
    complete: bool  # False: stopped early, the partial capture was kept
    sweeps: SweepCapture  # as saved in the session
    message: str = ""  # why it stopped early

    @property
    def n_points(self) -> int:
        return len(self.cloud.points) if self.cloud is not None else 0

    def outcome_text(self) -> str:
        """What the operator reads when the sweeps end."""
        if self.complete:
            return f"Sweeps complete: {self.n_points:,} points."
        return (f"Sweeps stopped early: the partial capture was kept and reconstructed ({self.n_points:,} points)."
                + (f" {self.message}" if self.message else ""))

    @property
    def fault(self) -> str | None:
        """Why the sweeps stopped early when it was a fault (LiDAR unplugged, protective stop,
        robot lost), not the operator's abort; None otherwise."""
        if self.complete or not self.message or "by the operator" in self.message:
            return None
        return self.message


@dataclass
class FoundChest:
    """The chest of a body seen before, by a previous examination (`chest_from_session`) or by
    the first look (`workflow.first_look`), for `plan_sweeps`."""

    region: planning.ChestRegion
    info: dict  # planning.chest_from_body's, + 'session' and 'atlas', or core.first_look's

    def summary(self) -> str:
        raised = (f", chest top raised {1000 * self.info['top_raised_m']:.0f} mm" if self.info["top_raised_m"]
                  else "")
        if "session" not in self.info:  # the first look's
            return (f"chest {1000 * self.info['length_m']:.0f} mm long the first look found (clavicles at "
                    f"{100 * self.info['clavicle_P_m']:.0f} cm, xiphoid at {100 * self.info['xiphoid_P_m']:.0f} cm "
                    f"along the bed{raised})")
        source = self.info.get("source") or f"atlas {self.info['atlas']}"
        return (f"chest {1000 * self.info['length_m']:.0f} mm long from the examination {self.info['session']} "
                f"({source}{raised})")

    @property
    def basis(self) -> str:
        return "previous examination" if "session" in self.info else "first look"


SWEEPS_PLANNED = "sweeps planned"  # the session event saying what the sweeps were planned over


def plan_record(chest: FoundChest | None) -> dict:
    """What the session's SWEEPS_PLANNED event keeps of the sweeps' basis: patient-free (a
    previous examination is not named: its folder name may be the patient's)."""
    if chest is None:
        return {"basis": "chest envelope"}
    keep = ("length_m", "clavicle_P_m", "xiphoid_P_m", "top_raised_m")
    return {"basis": chest.basis, **{k: float(chest.info[k]) for k in keep if chest.info.get(k) is not None}}


def chest_from_session(path, layout: planning.WorkcellLayout) -> FoundChest:
    """The chest found by a previous examination of the same patient (a session folder with a
    converged pose: from an atlas method, its best atlas' landmarks mapped into {B} by the
    fit's similarity T_B_template; from 'ours', the levels the fitted chest model's region
    gives, `core.shape_model.region_landmarks`; its cleaned cloud for the chest top), for shorter sweeps
    (planning.chest_from_body). Raises InputError or ValueError when the session has none."""
    from echogui.core.errors import InputError
    from echogui.core.io import read_cloud_ply
    from echogui.core.phantoms import phantom_landmarks

    session = Session.open(path, strict=False)
    if not session.has("pose"):
        raise InputError("no pose in this session", session.path)
    pose = session.load_pose()
    info = pose.get("registration_info") or {}
    atlas, model = info.get("best_atlas"), info.get("shape_model") or {}
    if not pose.get("converged"):
        raise InputError("its pose did not converge", session.path)
    if atlas and pose.get("T_B_template") is not None:
        T = np.asarray(pose["T_B_template"], float)
        lm = {k: T[:3, :3] @ v + T[:3, 3] for k, v in phantom_landmarks(atlas).items()}
    elif model.get("used") and model.get("vertices_B") is not None and model.get("T_B_P") is not None:
        # 'ours': the fitted chest model's region, cut at known distances from the landmarks
        lm = shape_model.region_landmarks(model["vertices_B"], model["T_B_P"], shape_model.load_members().region)
        atlas = None
    else:
        raise InputError(f"its pose has no atlas or chest model fit (method {pose.get('method')!r})", session.path)
    body = read_cloud_ply(session.file("clean_cloud"))[0] if session.has("clean_cloud") else None
    region, info = planning.chest_from_body(planning.chest_region(layout), lm, body)
    info.update(session=str(session.path), atlas=atlas or "", source=f"atlas {atlas}" if atlas else "its chest model fit")
    return FoundChest(region, info)


def plan_sweeps(devices: DeviceSet, T_C_L: np.ndarray, *, clearance_m: float, speed_m_s: float,
                params: AcquisitionParams = AcquisitionParams(), chest: FoundChest | None = None) -> PlannedSweeps:
    """The two sweeps over the left chest at `clearance_m`, each with the gate's verdict: over
    the layout's chest envelope, or over `chest` (a previous examination's, `chest_from_session`)."""
    region = planning.chest_region(devices.layout) if chest is None else chest.region
    paths = planning.sweep_paths(region, np.asarray(T_C_L), clearance_m=clearance_m, speed_m_s=speed_m_s)
    return gate_paths(devices, paths, params, chest)


def gate_paths(devices: DeviceSet, paths: list[planning.SweepPath], params: AcquisitionParams = AcquisitionParams(),
               chest: FoundChest | None = None) -> PlannedSweeps:
    """Linear passes with the gate's verdict on each (at `params.sweep_acc_m_s2`)."""
    verdicts, approved = [], []
    for p in paths:
        try:
            m = devices.envelope.approve_linear(p.T_start, p.T_end, p.speed_m_s, params.sweep_acc_m_s2)
        except SafetyViolation as exc:
            verdicts.append((False, list(exc.reasons)))
            approved.append(None)
        else:
            verdicts.append((True, []))
            approved.append(m)
    return PlannedSweeps(list(paths), verdicts, approved, chest)


_LIVE = ReconstructionParams(max_gap_fraction=1.0)  # for display: drop the samples in gaps, never refuse


def reused_starts(preview, devices: DeviceSet, paths: list[planning.SweepPath], params: AcquisitionParams):
    """The previewed sweeps' transfers (`preview_sweeps`) when the run would plan the same: the
    same paths, and parameters and gate obstacles unchanged since (`workflow.preview.reusable`;
    the capture still checks, per sweep, that the robot is where each transfer starts). None
    otherwise."""
    r = reusable(preview, devices, params)
    if r is None or "sweep_starts" not in r:
        return None
    same_paths = len(r["paths"]) == len(paths) and all(
        a is b or (np.allclose(a.T_start, b.T_start) and np.allclose(a.T_end, b.T_end) and a.speed_m_s == b.speed_m_s)
        for a, b in zip(r["paths"], paths))
    return r["sweep_starts"] if same_paths else None


def live_points(block: SampleBlock, robot: Robot, T_C_L: np.ndarray) -> np.ndarray:
    """A LiDAR block mapped into {B} for display, by core.reconstruction with the robot's poses
    around it (the reconstruction proper is made from the saved capture afterwards). Before
    the robot has streamed two poses around the block, its current pose stands for all.
    Samples in a gap of the robot stream are left out, however many: a block is a tenth of a
    second, one late tick of a loaded host is most of it, and the view is no reason to stop a
    sweep (the saved capture's reconstruction judges the gaps)."""
    t = np.asarray(block.t, float)
    if not len(t):
        return np.empty((0, 3))
    t_s, T_s = robot.history.window(t.min() - 0.05, t.max() + 0.05)
    if len(t_s) < 2:
        t_s = np.array([t.min() - 1.0, t.max() + 1.0])
        T_s = np.repeat(np.asarray(robot.state().T_B_C, float)[None], 2, axis=0)
    capture = SweepCapture(robot_t=np.asarray(t_s, float), robot_tcp_poses=np.asarray(T_s, float), lidar_t=t,
                           angle_deg=block.angle_deg, range_m=block.range_m, quality=block.quality,
                           sweep_index=np.zeros(len(t), np.int8))
    return reconstruct(capture, np.asarray(T_C_L, float), _LIVE).points


def run_sweeps(devices: DeviceSet, session: Session, paths: list[planning.SweepPath], T_C_L: np.ndarray, *,
               params: AcquisitionParams = AcquisitionParams(), on_points: Callable[[np.ndarray], None] | None = None,
               live_hz: float = 10.0, retreat: bool = False, surface_points: np.ndarray | None = None,
               chest: FoundChest | None = None, preview=None, progress: Progress = no_progress,
               stop: StopToken | None = None) -> SweepRun:
    """Retreat from near the body first if the operator confirmed it (`retreat`, with the
    scanned surface to check it against), then the sweeps, then the reconstruction from the
    saved capture. `on_points(points_B)` gets the live points at most `live_hz` times a second.
    A sweep stopped early (STOP, a fault) keeps and reconstructs what was captured. `chest`:
    what the paths were planned over (the plan's), said in the session (SWEEPS_PLANNED).
    `preview`: the `workflow.preview.preview_sweeps` of these paths; its transfers are run
    instead of planned again when nothing changed (`reused_starts`)."""
    clear_of_the_body(devices, surface_points, params=params, allow_retreat=retreat, progress=progress, stop=stop)
    session.log_event(SWEEPS_PLANNED, **plan_record(chest))
    pending: list[SampleBlock] = []
    last = [0.0]

    def flush():
        pts = [live_points(b, devices.robot, T_C_L) for b in pending]
        pending.clear()
        pts = [p for p in pts if len(p)]
        if pts and on_points is not None:
            on_points(np.vstack(pts))

    def on_samples(block, _sweep_index):
        # Blocks arrive at LiDAR rate; a view wants at most ~10 updates a second.
        pending.append(block)
        now = time.monotonic()
        if now - last[0] >= 1.0 / live_hz:
            last[0] = now
            flush()

    message = ""
    try:
        _arrays, complete = sweep_capture(devices.robot, devices.lidar, devices.envelope, paths, session, progress,
                                          stop, on_samples, params=params,
                                          starts=reused_starts(preview, devices, paths, params))
    except AcquisitionError as exc:
        # Abort, STOP, LiDAR unplugged, protective stop: keep what was captured, if anything.
        if not exc.partial:
            raise
        complete, message = False, str(exc)
        log.warning("sweeps ended early, keeping the partial capture: %s", message)
    flush()
    progress("reconstructing", 1.0)
    # Captured data is on disk before anything is computed from it (architecture rule).
    sweeps = session.load_sweeps()
    cloud = reconstruct(sweeps, np.asarray(T_C_L), ReconstructionParams())
    return SweepRun(cloud, bool(complete), sweeps, message)
