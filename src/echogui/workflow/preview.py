"""A motion before it moves: the joint paths of what is planned (the move to the pose, the
retreat, the sweeps with their transfers, a calibration or quick-check tour), each with the
gate's verdict, for the 3D view to draw as the arm's swept envelope (`drawing.robot.swept_envelope`) while the
operator decides. Approved motions carry the joint path the gate checked (`q_path`); a
refused one is drawn along its straight TCP line, as far as the arm reaches it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from echogui.core import kinematics as kin
from echogui.core.trajectory import LinearPath
from echogui.devices import motion
from echogui.devices.acquisition import AcquisitionParams, PlanRefused
from echogui.devices.capture import plan_sweep_start
from echogui.devices.safety import ApprovedMotion, SafetyViolation
from echogui.workflow.connect import DeviceSet
from echogui.workflow.control import Progress, StopToken, no_progress
from echogui.workflow.move import approach_envelope


MAX_JOINT_STEP_RAD = 0.5  # between two of a refused line's 24 samples: beyond it, a branch switch


@dataclass(frozen=True)
class PlannedPath:
    q_path: np.ndarray  # (n,6) joint angles along the motion
    approved: bool
    label: str = ""


@dataclass
class MotionPreview:
    paths: list[PlannedPath]
    approved: bool  # every motion approved: the plan may run
    reasons: list[str] = field(default_factory=list)  # the gate's, when it refused
    motions: list[ApprovedMotion] = field(default_factory=list)
    poses: int = 0  # a tour's: how many poses it visits
    plan: dict | None = None  # what the run may reuse instead of planning again (workflow.calibrate, .sweeps)

    def summary(self, what: str) -> str:
        """One line for the operator: what the plan does, how long, the gate's verdict."""
        size = f"{self.poses} poses, " if self.poses else ""
        if self.approved:
            return (f"{what}: {size}{len(self.motions)} motions, about {self.duration_s:.0f} s, all inside the "
                    "safety envelope (green in the 3D view)")
        return f"{what}: {size}REFUSED (red in the 3D view): " + "; ".join(self.reasons)

    @property
    def duration_s(self) -> float:
        return float(sum(motion.planned_duration(m) for m in self.motions))


def approved_paths(motions: list[ApprovedMotion], label: str = "") -> list[PlannedPath]:
    return [PlannedPath(np.asarray(m.q_path, float), True, label) for m in motions]


def refused_path(T_from, T_to, q_from, label: str = "", n: int = 24,
                 tcp_offset_m: float = kin.DEFAULT_TCP_OFFSET_M) -> PlannedPath:
    """A straight TCP line the gate refused, as joint angles tracking the IK branch from q_from
    (as the controller would), up to where the line leaves the reachable workspace."""
    T_ft = kin.tcp_transform(tcp_offset_m)
    path = LinearPath(np.asarray(T_from, float), np.asarray(T_to, float))
    q = np.asarray(q_from, float)
    out = [q]
    for T in path.poses(np.linspace(0.0, 1.0, n))[1:]:
        q_next = kin.ik_closest(T, q, T_ft)
        # unreachable, or a jump to another IK branch: the controller could not follow the
        # line past here, and drawing the flip would only hide the point where it fails
        if q_next is None or np.max(np.abs(q_next - q)) > MAX_JOINT_STEP_RAD:
            break
        out.append(q := q_next)
    return PlannedPath(np.asarray(out), False, label)


def reuse_record(devices: DeviceSet, params: AcquisitionParams, **plan) -> dict:
    """A `MotionPreview.plan`: what its run may reuse instead of planning again, stamped with
    the parameters and the gate's obstacles it was planned with (`reusable`)."""
    return {**plan, "params": params, "obstacles_version": devices.envelope.obstacles_version}


def reusable(preview: MotionPreview | None, devices: DeviceSet, params: AcquisitionParams) -> dict | None:
    """The preview's plan when a run with `params` would plan against the same obstacles with
    the same parameters; None otherwise (the caller checks what else its plan depends on)."""
    r = None if preview is None else preview.plan
    if r is None or r.get("obstacles_version") != devices.envelope.obstacles_version:
        return None
    try:
        same = r["params"] is params or bool(r["params"] == params)
    except (ValueError, TypeError):  # fields that do not compare as one truth value (arrays)
        same = False
    return r if same else None


def preview_move(devices: DeviceSet, T_target: np.ndarray, *, surface_points: np.ndarray | None = None,
                 params: AcquisitionParams = AcquisitionParams(), progress: Progress = no_progress,
                 stop: StopToken | None = None) -> MotionPreview:
    """What `workflow.move.move_to_pose` would do from where the robot is now: the same plan
    (`devices.motion.plan_move_to_pose`, with the scanned surface as the obstacle), or the
    straight line to the target in red with the gate's reasons. Nothing moves."""
    progress("planning", 0.0)
    st = devices.robot.state()
    envelope = approach_envelope(devices.envelope, surface_points)
    try:
        motions = motion.plan_move_to_pose(envelope, st.T_B_C, st.q, np.asarray(T_target, float), params=params)
    except PlanRefused as exc:
        reasons = list(exc.reasons) or [str(exc)]
        return MotionPreview([refused_path(st.T_B_C, T_target, st.q, "to the target")], False, reasons)
    return MotionPreview(approved_paths(motions, "to the target"), True, [], list(motions))


def preview_retreat(devices: DeviceSet, surface_points: np.ndarray | None,
                    params: AcquisitionParams = AcquisitionParams()) -> MotionPreview:
    """The retreat along the probe axis that `workflow.move.clear_of_the_body` makes from near
    the body before a transfer (`devices.motion.plan_retreat`, approved against the scanned
    surface as the motion is). No paths when the probe is clear already; when the gate refuses
    it, the line back along the axis in red with the reasons."""
    st = devices.robot.state()
    T0, q0 = np.asarray(st.T_B_C, float), np.asarray(st.q, float)
    near = approach_envelope(devices.envelope, surface_points)
    try:
        m = motion.plan_retreat(near, devices.envelope, T0, q0, params)
    except PlanRefused as exc:
        T1 = T0.copy()
        T1[:3, 3] -= params.max_retreat_m * T0[:3, 2]  # back out along -z_C, as far as a retreat may go
        return MotionPreview([refused_path(T0, T1, q0, "retreat")], False, list(exc.reasons) or [str(exc)])
    if m is None:
        return MotionPreview([], True)
    return MotionPreview(approved_paths([m], "retreat"), True, [], [m])


def preview_tour(devices: DeviceSet, T_from: np.ndarray, q_from: np.ndarray, poses: np.ndarray,
                 params: AcquisitionParams = AcquisitionParams(), label: str = "pose") -> MotionPreview:
    """A tour of poses (the calibration's, the quick check's) as the capture plans it
    (`devices.motion.plan_calibration_tour`), each transfer with the gate's verdict. A pose
    outside the envelope, or a hop the gate approves no path for: the tour drawn hop by hop
    as far as it is approved, the refused hop along its straight line in red."""
    poses = np.asarray(poses, float)
    env = devices.envelope
    reasons = [f"{label} {k + 1}: {'; '.join(v.reasons)}" for k, v in enumerate(env.check_pose(T) for T in poses)
               if not v.ok]
    if not reasons:
        try:
            tour = motion.plan_calibration_tour(env, T_from, q_from, poses, params)
        except PlanRefused as exc:
            reasons = list(exc.reasons) or [str(exc)]
        else:
            paths = [p for k, ms in enumerate(tour) for p in approved_paths(list(ms), f"to {label} {k + 1}")]
            return MotionPreview(paths, True, [], [m for ms in tour for m in ms], poses=len(poses),
                                 plan={"poses": poses, "tour": tour, "T_from": np.asarray(T_from, float),
                                       "q_from": np.asarray(q_from, float)})
    paths, motions = [], []
    T, q = np.asarray(T_from, float), np.asarray(q_from, float)
    for k, P in enumerate(poses):
        try:
            ms = motion.plan_transfer(env, T, q, P, params)
        except PlanRefused:
            paths.append(refused_path(T, P, q, f"to {label} {k + 1}"))
            break
        paths += approved_paths(ms, f"to {label} {k + 1}")
        motions += ms
        if ms:
            T, q = np.asarray(ms[-1].T_to, float), np.asarray(ms[-1].q_to, float)
    return MotionPreview(paths, False, reasons, motions, poses=len(poses))


def preview_sweeps(devices: DeviceSet, planned, params: AcquisitionParams = AcquisitionParams()) -> MotionPreview:
    """The planned sweeps (`workflow.sweeps.PlannedSweeps`) with their verdicts, and the
    transfers that take the arm to each, as the capture plans them
    (`devices.capture.plan_sweep_start`: from where the robot is now, then from where the
    previous sweep ends, each sweep from the end the arm reaches sooner). A refused sweep is
    drawn from its start along its line, on the IK branch nearest home; a refused transfer
    along its straight line. After a refusal the arm's start for the next sweep is unknown:
    that sweep is drawn alone."""
    paths, reasons, motions = [], [], []
    starts: list = []  # per sweep, plan_sweep_start's result, for the run (None: not planned)
    st = devices.robot.state()
    at: tuple[np.ndarray, np.ndarray] | None = (np.asarray(st.T_B_C, float), np.asarray(st.q, float))
    for i, (p, (ok, why), m) in enumerate(zip(planned.paths, planned.verdicts, planned.approved)):
        starts.append(None)
        label = f"sweep {i + 1}"
        if not ok or m is None:
            reasons += [f"{label}: {r}" for r in why]
            q0 = kin.ik_nearest_home(p.T_start, kin.tcp_transform(devices.envelope.config.tcp_offset_m))
            if q0 is not None:
                paths.append(refused_path(p.T_start, p.T_end, q0, label))
            at = None
            continue
        if at is None:
            paths += approved_paths([m], label)
            motions.append(m)
            continue
        T, q = at
        try:
            transfer, T_first, T_last = plan_sweep_start(devices.envelope, _At(T, q), p, params)
            q_first = np.asarray(transfer[-1].q_to, float) if transfer else q
            sweep = devices.envelope.approve_linear(T_first, T_last, p.speed_m_s, params.sweep_acc_m_s2,
                                                    q_from=q_first)
        except (PlanRefused, SafetyViolation) as exc:
            reasons.append(f"the move to {label}: {'; '.join(exc.reasons) or exc}")
            paths.append(refused_path(T, p.T_start, q, f"to {label}"))
            paths += approved_paths([m], label)
            motions.append(m)
            at = None
            continue
        paths += approved_paths(list(transfer), f"to {label}") + approved_paths([sweep], label)
        motions += [*transfer, sweep]
        starts[-1] = (transfer, T_first, T_last)
        at = (np.asarray(sweep.T_to, float), np.asarray(sweep.q_to, float))
    approved = bool(planned.all_approved) and not reasons
    reuse = reuse_record(devices, params, sweep_starts=starts, paths=list(planned.paths)) if approved else None
    return MotionPreview(paths, approved, reasons, motions, plan=reuse)


@dataclass(frozen=True)
class _At:
    """Where the arm is when a motion starts: what `plan_sweep_start` reads of a robot state."""

    T_B_C: np.ndarray
    q: np.ndarray
