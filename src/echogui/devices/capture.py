"""Time-stamped captures from the robot and the LiDAR: the calibration tour (LiDAR revolutions
recorded at each pose) and the two linear sweeps.

Captured data goes to the session as it is captured: the calibration capture after every
pose, the sweep capture about once a second while sweeping (by a writer thread, so the loop
that watches STOP and the robot never waits for the disk). An abort, a LiDAR unplug, a
protective stop or a lost robot keeps everything captured so far, marked incomplete.
"""

from __future__ import annotations

import threading
import time
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core.calibration import CalibrationParams, check_pose_diversity
from echogui.core.errors import DegenerateCalibrationError
from echogui.core.planning import SweepPath
from echogui.core.sweep_capture import SweepCapture
from echogui.devices.acquisition import (AcquisitionAborted, AcquisitionError, AcquisitionParams, PlanRefused,
                                         ProgressFn, explain, is_stopped, notify, stop_robot)
from echogui.devices.interfaces import Lidar, Robot
from echogui.devices.lidar.samples import SampleBlock
from echogui.devices.motion import (execute_motion, plan_calibration_tour, plan_transfer, planned_duration, run_motions,
                                    starts_at, state_after)
from echogui.devices.safety import SafetyEnvelope, SafetyViolation


def _drain(lidar: Lidar) -> list:
    """Every LiDAR block queued now (raises the driver's error if its reader failed)."""
    blocks = []
    while True:
        b = lidar.read(0.0)
        if b is None:
            return blocks
        blocks.append(b)


def _settle(lidar: Lidar, stop: threading.Event | None, seconds: float, poll_s: float) -> float:
    """Dwell after a move, watching STOP and draining what the LiDAR sends meanwhile; returns
    when the dwell ended (host monotonic s)."""
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        if is_stopped(stop):
            raise AcquisitionAborted("stopped by the operator")
        _drain(lidar)
        time.sleep(poll_s)
    return t_end


def _check_poses_in_envelope(envelope: SafetyEnvelope, poses) -> None:
    bad = []
    for k, T in enumerate(poses):
        v = envelope.check_pose(T)
        if not v.ok:
            bad.append(f"pose {k + 1}: {'; '.join(v.reasons)}")
    if bad:
        raise PlanRefused(f"{len(bad)} of {len(poses)} planned poses are outside the safety envelope, "
                          "nothing was moved: " + " | ".join(bad), bad)


def _record_revolutions(robot: Robot, lidar: Lidar, stop: threading.Event | None, revolutions: int, t_from: float,
                        timeout_s: float):
    """`revolutions` complete LiDAR revolutions measured after t_from (start flag to start
    flag), while watching STOP and robot faults."""
    got, flags = [], 0
    last = time.monotonic()
    while flags < revolutions + 1:
        if is_stopped(stop):
            raise AcquisitionAborted("stopped by the operator")
        fault = robot.fault()
        if fault is not None:
            raise fault
        b = lidar.read(0.05)
        now = time.monotonic()
        if b is None:
            if now - last > timeout_s:
                raise AcquisitionError(f"the LiDAR sent no samples for {timeout_s:.0f} s")
            continue
        last = now
        b = b.select(b.t >= t_from)
        if not len(b.t):
            continue
        if not got and flags == 0:
            first = np.flatnonzero(b.start_flag)
            if not first.size:
                continue
            b = b.select(np.arange(len(b.t)) >= first[0])
        got.append(b)
        flags += int(np.count_nonzero(b.start_flag))
    cat = {f: np.concatenate([getattr(b, f) for b in got])
           for f in ("t", "angle_deg", "range_m", "quality", "start_flag")}
    end = np.flatnonzero(cat["start_flag"])[revolutions]
    return {k: v[:end] for k, v in cat.items()}


def _held_pose(robot: Robot, t0: float, t1: float, params: AcquisitionParams, k: int) -> np.ndarray:
    """The pose the robot reported while recording (the middle sample of the window), after
    checking that it held still."""
    t, T = robot.history.window(t0, t1)
    if len(t) < 2:
        return np.asarray(robot.state().T_B_C, float)
    mid = T[len(T) // 2]
    dp = float(np.max(np.linalg.norm(T[:, :3, 3] - mid[:3, 3], axis=1)))
    rel = np.einsum("ji,njk->nik", mid[:3, :3], T[:, :3, :3])
    dr = float(np.degrees(np.max(Rotation.from_matrix(rel).magnitude())))
    if dp > params.still_tolerance_m or dr > params.still_tolerance_deg:
        raise AcquisitionError(f"the robot moved {dp * 1000:.2f} mm / {dr:.2f} deg while recording pose {k + 1}")
    return np.array(mid)


def calibrate_capture(robot: Robot, lidar: Lidar, envelope: SafetyEnvelope, poses: np.ndarray, session=None,
                      progress: ProgressFn | None = None, stop: threading.Event | None = None,
                      params: AcquisitionParams = AcquisitionParams(), schedule=None,
                      purpose: str = "calibration", tour: list | None = None) -> dict:
    """Visit the K calibration poses, record `revolutions_per_pose` LiDAR revolutions at
    each, and return the contract calibration capture, saved to the session after every pose.

    Before anything moves: the pose set's diversity (core.calibration.check_pose_diversity;
    a degenerate plan raises DegenerateCalibrationError with its findings and advice) and
    every pose against the envelope (PlanRefused). `tcp_poses` are the poses the robot
    reported while recording, not the planned ones.

    `schedule` (core.calibration_schedule.CalibrationSchedule): how many revolutions each pose
    records (`revolutions(k)`), shown each recorded pose (`observe`), and asked after each
    whether the capture is `enough()`: then the tour ends there. `purpose="check"`: the quick
    check of a stored calibration (a few poses, no diversity requirement, saved as the
    session's check capture). `tour`: the transfers `plan_calibration_tour` planned for these
    poses before (a preview the operator saw): not planned again; a hop whose start is not where
    the robot stands is planned from there, as always.
    """
    poses = np.asarray(poses, dtype=float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or not np.all(np.isfinite(poses)):
        raise PlanRefused(f"calibration poses must be a finite (K,4,4) array, got shape {poses.shape}")
    cal = params.calibration or CalibrationParams()
    nominal = None if cal.nominal_T_C_L is None else np.asarray(cal.nominal_T_C_L, float)
    if purpose == "calibration":
        report = check_pose_diversity(poses, cal, nominal)
        if not report.ok:
            raise DegenerateCalibrationError(f"calibration plan refused before moving: {report.message()}")
    save = None if session is None else (session.save_calibration_capture if purpose == "calibration"
                                         else session.save_calibration_check_capture)
    _check_poses_in_envelope(envelope, poses)
    K = len(poses)
    tcp, idx, ang, rng, qual = [], [], [], [], []

    def arrays():
        if not tcp:
            return None
        return {"tcp_poses": np.stack(tcp), "pose_index": np.concatenate(idx).astype(np.int32),
                "angle_deg": np.concatenate(ang).astype(float), "range_m": np.concatenate(rng).astype(float),
                "quality": np.concatenate(qual).astype(np.uint8)}

    started_scan = not getattr(lidar, "scanning", False)
    k = 0
    notify(progress, "planning the tour", 0.0)
    try:
        st = robot.state()
        if tour is None or len(tour) != len(poses):
            tour = plan_calibration_tour(envelope, st.T_B_C, st.q, poses, params)
    except PlanRefused as exc:
        raise PlanRefused(f"the calibration tour is refused before moving: {exc}", exc.reasons) from exc
    except Exception as exc:
        cls = AcquisitionAborted if isinstance(exc, AcquisitionAborted) else AcquisitionError
        raise cls(f"calibration capture stopped before the first move: {explain(exc, robot, lidar)}") from exc
    try:
        if started_scan:
            lidar.start_scan()
        for k, T in enumerate(poses):
            notify(progress, f"moving to pose {k + 1}/{K}", k / K)
            st = robot.state()
            motions = tour[k]
            if motions and not starts_at(motions[0], st):  # not where the plan expected it: plan from here
                motions = plan_transfer(envelope, st.T_B_C, st.q, T, params)
            run_motions(robot, motions, stop, params, on_tick=lambda: _drain(lidar))
            t_settle = _settle(lidar, stop, params.settle_s, 0.01)
            notify(progress, f"recording pose {k + 1}/{K}", (k + 0.5) / K)
            revs = params.revolutions_per_pose if schedule is None else schedule.revolutions(k)
            rec = _record_revolutions(robot, lidar, stop, revs, t_settle, params.lidar_timeout_s)
            tcp.append(_held_pose(robot, rec["t"][0], rec["t"][-1], params, k))
            n = len(rec["t"])
            idx.append(np.full(n, k, np.int32))
            ang.append(rec["angle_deg"])
            rng.append(rec["range_m"])
            qual.append(rec["quality"])
            if save is not None:
                save(arrays())
            if schedule is not None:
                schedule.observe(k, tcp[-1], rec["angle_deg"], rec["range_m"], revs)
                if k + 1 < K and schedule.enough(arrays()):
                    notify(progress, f"sigma target met after {k + 1} of {K} planned poses", 1.0)
                    break
        notify(progress, "calibration capture complete", 1.0)
        return arrays()
    except PlanRefused as exc:
        stop_robot(robot)
        exc.partial = session is not None and bool(tcp)
        raise PlanRefused(f"at pose {k + 1}/{K}: {exc}" + _kept(tcp, K, exc.partial), exc.reasons) from exc
    except Exception as exc:
        stop_robot(robot, exc)
        saved = session is not None and bool(tcp)
        cls = AcquisitionAborted if isinstance(exc, AcquisitionAborted) else AcquisitionError
        raise cls(f"calibration capture stopped at pose {k + 1}/{K}: {explain(exc, robot, lidar)}"
                  + _kept(tcp, K, saved),
                  partial=saved) from exc
    finally:
        if started_scan:
            _safe_stop_scan(lidar)


def _kept(tcp, K, saved) -> str:
    return f" ({len(tcp)} of {K} poses captured" + (", saved)" if saved else ")")


class _SweepWriter:
    """Saves the latest snapshot of the sweep capture (marked incomplete) on its own thread,
    so the loop that watches STOP and the robot never waits for the disk. `close()` drops
    what is pending and waits for a save in progress, so the caller's final save is the last
    word; a failed save is kept in `error` and raised by `check()`."""

    def __init__(self, session, build):
        self.session, self.build = session, build
        self._pending = None
        self._cv = threading.Condition()
        self._closed = False
        self.error: Exception | None = None
        self.saves = 0
        self._thread = None
        if session is not None:
            self._thread = threading.Thread(target=self._loop, name="sweep-writer", daemon=True)
            self._thread.start()

    def submit(self, snapshot) -> None:
        if self._thread is None:
            return
        with self._cv:
            self._pending = snapshot
            self._cv.notify()

    def _loop(self):
        while True:
            with self._cv:
                while self._pending is None and not self._closed:
                    self._cv.wait()
                snap, self._pending = self._pending, None
                if self._closed:  # the caller's final save supersedes anything pending
                    return
            try:
                a = self.build(*snap)
                if a is not None:
                    self.session.save_sweep_capture(a, complete=False)
                    self.saves += 1
            except Exception as exc:  # reported to the sweep loop by check()
                self.error = exc

    def check(self):
        if self.error is not None:
            raise AcquisitionError(f"cannot save the sweep capture: {self.error}")

    def close(self, timeout_s: float = 10.0) -> None:
        if self._thread is None:
            return
        with self._cv:
            self._closed = True
            self._pending = None
            self._cv.notify_all()
        self._thread.join(timeout_s)
        self._thread = None


def _sweep_arrays(robot: Robot, blocks: list[tuple[SampleBlock, int]],
                  windows: list[tuple[float, float]]) -> SweepCapture | None:
    """The sweep capture from (block, sweep index) pairs and the sweep windows; the robot
    stream is the history over each window (±50 ms), in time order."""
    if not blocks or not windows:
        return None
    rts, rTs, last = [], [], -np.inf
    for t0, t1 in windows:
        t, T = robot.history.window(t0 - 0.05, t1 + 0.05)
        keep = t > last
        if keep.any():
            rts.append(t[keep])
            rTs.append(T[keep])
            last = float(t[keep][-1])
    if not rts or sum(len(t) for t in rts) < 2:
        return None

    def cat(name):
        return np.concatenate([getattr(b, name) for b, _ in blocks])

    return SweepCapture(robot_t=np.concatenate(rts).astype(float), robot_tcp_poses=np.concatenate(rTs).astype(float),
                        lidar_t=cat("t").astype(float), angle_deg=cat("angle_deg").astype(float),
                        range_m=cat("range_m").astype(float), quality=cat("quality").astype(np.uint8),
                        sweep_index=np.concatenate([np.full(len(b.t), i, np.int8) for b, i in blocks]))


def check_sweep_paths(envelope: SafetyEnvelope, paths, params: AcquisitionParams = AcquisitionParams()) -> None:
    """Every sweep through the gate before anything moves (from the arm's usual branch; the
    sweep is approved again from the robot's actual joints when it starts). PlanRefused lists
    each refusal."""
    bad = []
    for i, p in enumerate(paths):
        if not (np.isfinite(p.speed_m_s) and p.speed_m_s > 0):
            bad.append(f"sweep {i + 1}: speed must be positive, got {p.speed_m_s}")
            continue
        try:
            envelope.approve_linear(p.T_start, p.T_end, p.speed_m_s, params.sweep_acc_m_s2)
        except SafetyViolation as exc:
            bad.append(f"sweep {i + 1}: {exc}")
    if bad:
        raise PlanRefused("the safety gate refuses the sweep plan, nothing was moved: " + " | ".join(bad), bad)


def plan_sweep_start(envelope: SafetyEnvelope, st, path: SweepPath, params: AcquisitionParams):
    """(approved transfer to where the sweep starts, that start, its end). With
    `sweep_from_either_end` the sweep runs from whichever end of its line the robot reaches
    sooner (the planned transfer durations): the second sweep then starts where the first
    ended instead of travelling back over the chest, and the first starts at the end that a
    straight move from the board reaches. It is the same line either way, so the same
    approval, and it is approved again from the robot's joints before it runs. PlanRefused
    when neither end can be reached."""
    a, b = np.asarray(path.T_start, float), np.asarray(path.T_end, float)
    options, refusals = [], []
    for T_first, T_last in ((a, b), (b, a)) if params.sweep_from_either_end else ((a, b),):
        try:
            ms = plan_transfer(envelope, st.T_B_C, st.q, T_first, params)
        except PlanRefused as exc:
            refusals.append(exc)
            continue
        options.append((sum(planned_duration(m) for m in ms), ms, T_first, T_last))
    if not options:
        raise refusals[0]
    _t, ms, T_first, T_last = min(options, key=lambda o: o[0])
    return ms, T_first, T_last


def _starts_here(start, st) -> bool:
    """Whether a sweep start planned ahead begins where the robot is: its transfer's first
    motion, or with no transfer the sweep's own first end."""
    transfer, T_first, _ = start
    if transfer:
        return starts_at(transfer[0], st)
    return bool(np.linalg.norm(np.asarray(st.T_B_C)[:3, 3] - np.asarray(T_first)[:3, 3]) <= 1e-4)


def sweep_capture(robot: Robot, lidar: Lidar, envelope: SafetyEnvelope, paths: list[SweepPath], session=None,
                  progress: ProgressFn | None = None, stop: threading.Event | None = None,
                  on_samples: Callable[[object, int], None] | None = None,
                  params: AcquisitionParams = AcquisitionParams(),
                  starts: list | None = None) -> tuple[SweepCapture, bool]:
    """Run the linear sweeps, recording LiDAR samples only while a sweep moves. Each runs
    along its planned line, from the end the robot reaches sooner
    (`params.sweep_from_either_end`): the second sweep starts where the first ended.
    `starts`: per sweep, `plan_sweep_start`'s result planned ahead (a preview's), used when
    the robot is where it starts (else, or None, planned here from where the robot is).

    Returns (capture arrays, complete=True). On STOP, a robot fault, a lost robot or LiDAR,
    the robot is stopped, the capture so far is saved marked incomplete and an
    AcquisitionError (AcquisitionAborted for STOP) says what happened and what was kept
    (`partial`). `on_samples(block, sweep_index)` gets every recorded LiDAR block as it
    arrives (live display); it runs on this thread, so it must be quick.
    """
    paths = list(paths)
    if not paths:
        raise PlanRefused("no sweep paths given")
    check_sweep_paths(envelope, paths, params)
    blocks: list[tuple[object, int]] = []
    windows: list[tuple[float, float]] = []
    writer = _SweepWriter(session, lambda b, w: _sweep_arrays(robot, b, w))
    started_scan = not getattr(lidar, "scanning", False)
    n = len(paths)
    i = 0
    where = ["before the first sweep"]
    try:
        if started_scan:
            lidar.start_scan()
        for i, path in enumerate(paths):
            where[0] = f"moving to the start of sweep {i + 1}/{n}"
            notify(progress, where[0], i / n)
            st = robot.state()
            ahead = starts[i] if starts is not None and i < len(starts) else None
            if ahead is not None and _starts_here(ahead, st):
                transfer, T_first, T_last = ahead
            else:
                transfer, T_first, T_last = plan_sweep_start(envelope, st, path, params)
            run_motions(robot, transfer, stop, params, on_tick=lambda: _drain(lidar))
            _settle(lidar, stop, params.sweep_settle_s, 0.005)
            _drain(lidar)  # what the LiDAR saw before the sweep is not part of it
            st = robot.state()
            try:
                m = envelope.approve_linear(st.T_B_C, T_last, path.speed_m_s, params.sweep_acc_m_s2, q_from=st.q)
            except SafetyViolation as exc:
                raise PlanRefused(f"the safety gate refuses sweep {i + 1} from where the robot is: {exc}",
                                  exc.reasons) from None
            where[0] = f"during sweep {i + 1}/{n}"
            t0 = time.monotonic()
            windows.append((t0, t0))
            last_save = [t0]

            def tick(i=i, t0=t0):
                now = time.monotonic()
                for b in _drain(lidar):
                    b = b.select(b.t >= t0)
                    if len(b.t):
                        blocks.append((b, i))
                        if on_samples is not None:
                            on_samples(b, i)
                windows[-1] = (t0, now)
                writer.check()
                if now - last_save[0] >= params.save_interval_s:
                    writer.submit((list(blocks), list(windows)))
                    last_save[0] = now
                notify(progress, f"sweep {i + 1}/{n}", (i + robot.progress()) / n)

            execute_motion(robot, m, stop, params, tick)
            t1 = time.monotonic()
            windows[-1] = (t0, t1)
            for b in _drain(lidar):
                b = b.select((b.t >= t0) & (b.t <= t1))
                if len(b.t):
                    blocks.append((b, i))
                    if on_samples is not None:
                        on_samples(b, i)
        writer.close()
        writer.check()
        # the robot stream must cover the last samples of the last sweep (and its 50 ms margin)
        state_after(robot, windows[-1][1] + 0.05)
        arrays = _sweep_arrays(robot, blocks, windows)
        if arrays is None:
            raise AcquisitionError("the sweeps recorded no LiDAR samples")
        if session is not None:
            session.save_sweep_capture(arrays, complete=True)
        notify(progress, "sweeps complete", 1.0)
        return arrays, True
    except Exception as exc:
        stop_robot(robot, exc)
        writer.close()
        saved = False
        note = ""
        try:
            a = _sweep_arrays(robot, blocks, windows)
            if session is not None and a is not None:
                session.save_sweep_capture(a, complete=False)
                saved = True
        except Exception as save_exc:  # say so: the operator must know the data is not on disk
            note = f" (saving failed: {save_exc})"
        count = sum(len(b.t) for b, _ in blocks)
        kept = (f"the {count} samples captured so far are saved, marked incomplete" if saved
                else f"nothing was saved{note}" if count == 0 or session is None
                else f"the {count} samples captured were not saved{note}")
        msg = f"sweeps stopped {where[0]}: {explain(exc, robot, lidar)}; {kept}"
        if isinstance(exc, PlanRefused) and not blocks:
            raise PlanRefused(msg, exc.reasons) from exc
        cls = AcquisitionAborted if isinstance(exc, AcquisitionAborted) else AcquisitionError
        raise cls(msg, partial=saved) from exc
    finally:
        writer.close()
        if started_scan:
            _safe_stop_scan(lidar)


def _safe_stop_scan(lidar: Lidar) -> None:
    try:
        lidar.stop_scan()
    except Exception:  # an unplugged LiDAR cannot be stopped; the error is already raised
        pass
