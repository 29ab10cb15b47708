"""The live world: LiDAR unplugged, protective stop, robot connection dropped and controller
restarted at a random moment of a calibration, the sweeps or the move to the pre-contact
pose, on the simulated world through the real drivers and devices.capture / devices.motion
(what the GUI's workers run).

Each trial runs the phase on a worker thread as the app does, injects the fault after a
random delay, presses STOP 0.3 s later (the operator's reflex), and checks:
- responsive: this (the "GUI") thread was never held up more than RESPONSIVE_S;
- STOP works: the stop returned within STOP_S (a RobotError from a lost robot is an answer);
- the motion halts: the simulated arm stands still within HALT_S of the fault (and stays so
  for STILL_S);
- nothing lost: every LiDAR block the sweep showed the operator is in the session's sweeps,
  every calibration pose finished before the fault is in its calibration capture;
- one clear message: the phase ended in one AcquisitionError of one line naming the fault.
A phase that ends before its fault counts as "fault too late" (and is still checked).
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core import calibration_planning, planning
from echogui.core.geometry import make_T
from echogui.core.session import Session
from echogui.devices import acquisition as acq
from echogui.devices import capture, motion
from echogui.devices.lidar.c1 import RPLidarC1
from echogui.devices.profile import DeviceProfile, start_world
from echogui.devices.robot import kinematics as kin
from echogui.devices.robot.errors import RobotError
from echogui.devices.robot.ur import URRobot
from echogui.devices.safety import SafetyConfig, SafetyEnvelope

FAULTS = ("lidar unplug", "protective stop", "robot disconnect", "controller restart")
PHASES = ("calibration", "sweeps", "move to pose")
RESPONSIVE_S, STOP_S, HALT_S, JOIN_S, STILL_S = 0.5, 3.0, 3.0, 30.0, 0.5
WORDS = {"lidar unplug": ("lidar",), "protective stop": ("protective stop",),
         "robot disconnect": ("lost", "disconnect", "ended", "connection"),
         "controller restart": ("lost", "disconnect", "ended", "connection")}
# A fault the phase does not touch (the move to the pose uses no LiDAR): the operator's STOP
# ends it, and says so; the device monitor's banner is what reports the LiDAR.
UNTOUCHED = {("lidar unplug", "move to pose"): ("stopped by the operator",)}
# How long each phase runs without a fault on the simulated world (measured on the 2-core
# host: 14.0 / 11.2 / 4.5 s); `run(..., durations=None)` measures them again.
DURATIONS_S = {"calibration": 14.0, "sweeps": 11.0, "move to pose": 4.5}
LAYOUT = planning.DEFAULT_LAYOUT
PARAMS = acq.AcquisitionParams(move_speed_m_s=0.25, move_acc_m_s2=1.2, joint_speed_rad_s=1.05,
                               joint_acc_rad_s2=1.4, settle_s=0.05, revolutions_per_pose=1, lidar_timeout_s=2.0)


def _precontact_target() -> np.ndarray:
    c = planning.chest_region(LAYOUT)
    R = Rotation.from_rotvec(np.radians(20.0) * np.array([0.0, 1.0, 0.0])).as_matrix() @ kin.tool_down_rotation()
    return make_T(R, c.center_B + 0.08 * c.left_axis + [0.0, 0.02, 0.04])


class Cell:
    """One simulated world and the app's drivers connected to it."""

    def __init__(self, host: str):
        self.world = start_world(DeviceProfile(robot_host=host, phantom="standin", seed=1), timeout_s=60.0)
        self.envelope = SafetyEnvelope(SafetyConfig(**LAYOUT.safety_hints()))
        self.robot = self.lidar = None
        self.poses = calibration_planning.calibration_poses(LAYOUT.board_T_B, n=8, seed=0)  # 6 is too few to plan
        self.sweeps = planning.sweep_paths(planning.chest_region(LAYOUT), planning.NOMINAL_T_C_L, length_m=0.06)
        self.cal = dataclasses.replace(PARAMS, calibration=None)
        self.reset()

    def status(self) -> dict:
        return json.loads(self.world.command("status"))["robot"]

    def reset(self) -> None:
        """Clean state for the next trial: faults cleared, arm home, drivers connected (only
        what the fault broke is reconnected)."""
        for _ in range(100):  # a restarted controller takes a moment to listen again
            if self.world.command("clear full") == "ok":
                break
            time.sleep(0.1)
        self.world.command("home")
        if not Path(self.world.lidar_port).exists():  # unplugged: plug it in again
            self.world.command("lidar start")
            if self.lidar is not None:
                self.lidar.close()
                self.lidar = None
        if self.lidar is None:
            self.lidar = RPLidarC1(self.world.lidar_port, stream_timeout_s=2.0)
            self.lidar.open()
        r = self.robot
        if r is not None and r.is_connected() and r.fault() is not None:
            try:
                r.recover_protective_stop(timeout_s=5.0)
            except RobotError:
                pass
        if r is None or not r.is_connected() or r.fault() is not None or r.state().runtime_state != 2:
            if r is not None:
                r.disconnect()
            deadline = time.monotonic() + 30
            while True:
                try:
                    self.robot = URRobot(self.world.robot_host, stale_after_s=2.0)
                    self.robot.connect(10.0)
                    break
                except RobotError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.2)
        self.robot.wait_for_sample(time.monotonic() + 0.01, 1.0)  # the state after "home"

    def close(self) -> None:
        for dev in (self.lidar, self.robot):
            if dev is None:
                continue
            try:
                (dev.close if dev is self.lidar else dev.disconnect)()
            except Exception:  # noqa: BLE001 - teardown of a faulted device
                pass
        self.world.stop()


def _inject(cell: Cell, fault: str) -> None:
    cmd = {"lidar unplug": "lidar unplug", "protective stop": "pstop", "robot disconnect": "drop close",
           "controller restart": "restart 0.5"}[fault]
    reply = cell.world.command(cmd)
    if reply != "ok":
        raise RuntimeError(f"the world refused {cmd!r}: {reply}")


def trial(cell: Cell, fault: str, phase: str, delay_s: float, workdir: Path) -> dict:
    session = Session.create(workdir, "trial")
    stop = threading.Event()
    events: list[tuple[float, str]] = []
    shown: list = []
    outcome: dict = {}

    def progress(stage, fraction):
        events.append((time.monotonic(), stage))

    def work():
        try:
            if phase == "calibration":
                capture.calibrate_capture(cell.robot, cell.lidar, cell.envelope, cell.poses, session, progress, stop,
                                          cell.cal)
            elif phase == "sweeps":
                capture.sweep_capture(cell.robot, cell.lidar, cell.envelope, cell.sweeps, session, progress, stop,
                                      lambda b, i: shown.append(np.array(b.t)), PARAMS)
            else:
                motion.move_to_pose(cell.robot, cell.envelope, _precontact_target(), progress=progress, stop=stop,
                                    params=PARAMS)
            outcome["ok"] = True
        except acq.AcquisitionError as exc:
            outcome["error"] = exc
        except Exception as exc:  # noqa: BLE001 - anything else escaping a phase is a finding
            outcome["other"] = exc

    t_start = time.monotonic()
    worker = threading.Thread(target=work, name="fault-trial", daemon=True)
    worker.start()
    lag = 0.0
    t_fault = t_start + delay_s
    injected = stopped = False
    stop_s = None
    while worker.is_alive() and time.monotonic() < t_fault + JOIN_S:
        t = time.monotonic()
        time.sleep(0.005)
        lag = max(lag, time.monotonic() - t - 0.005)
        if not injected and time.monotonic() >= t_fault:
            _inject(cell, fault)
            t_fault = time.monotonic()  # in effect now (an unplug takes the emulator a moment)
            watch = HaltWatch(cell, t_fault)
            injected = True
        if injected and not stopped and time.monotonic() >= t_fault + 0.3:
            t0 = time.monotonic()
            stop.set()
            try:
                cell.robot.stop()
            except RobotError:
                pass  # a lost robot answers STOP with an error; the program was stopped another way
            stop_s = time.monotonic() - t0
            stopped = True
    late = not injected
    if late:  # the phase ended first: the fault still hits the idle cell
        _inject(cell, fault)
        t_fault = time.monotonic()
        watch = HaltWatch(cell, t_fault)
    worker.join(JOIN_S)
    if not stopped:  # the phase gave up before the operator's reflex: STOP must still answer
        t0 = time.monotonic()
        stop.set()
        try:
            cell.robot.stop()
        except RobotError:
            pass
        stop_s = time.monotonic() - t0
    hang = worker.is_alive()
    halted = watch.halted()
    res = {"fault": fault, "phase": phase, "delay_s": round(delay_s, 2), "late": late, "hang": hang,
           "responsive": lag <= RESPONSIVE_S, "lag_s": round(lag, 3),
           "stop_ok": stop_s is not None and stop_s <= STOP_S, "halted": halted}
    res["kept"] = _kept(session, phase, events, shown, t_fault)
    msg = outcome.get("error")
    if late:
        res["message_ok"] = "other" not in outcome
    else:
        text = str(msg) if msg is not None else ""
        res["message_ok"] = (msg is not None and "\n" not in text and 0 < len(text) < 600
                             and any(w in text.lower() for w in UNTOUCHED.get((fault, phase), WORDS[fault])))
    res["message"] = (str(msg) if msg is not None else repr(outcome.get("other", "")))[:240]
    return res


class HaltWatch:
    """Polls the simulated arm from the fault on (20 Hz, on its own thread, so a slow phase
    cannot hide when the arm stopped): halted when it stood still within HALT_S."""

    def __init__(self, cell: Cell, t_fault: float):
        self.cell, self.t_fault = cell, t_fault
        self.t_still: float | None = None
        self._thread = threading.Thread(target=self._poll, name="halt-watch", daemon=True)
        self._thread.start()

    def _poll(self) -> None:
        while time.monotonic() < self.t_fault + HALT_S + 1.0:
            try:
                st = self.cell.status()
            except Exception:  # noqa: BLE001 - the world answers its own stdin even while restarting
                st = None
            now = time.monotonic()
            if st is not None and not st["moving"] and max(abs(v) for v in st["tcp_speed"]) < 1e-9:
                if self.t_still is None:
                    self.t_still = now
                elif now - self.t_still >= STILL_S:
                    return  # it stays halted
            else:
                self.t_still = None  # it moved again
            time.sleep(0.05)

    def halted(self) -> bool:
        self._thread.join()
        return self.t_still is not None and self.t_still - self.t_fault <= HALT_S


def _kept(session: Session, phase: str, events, shown, t_fault: float) -> bool:
    try:
        s = Session.open(session.path)
    except Exception:  # noqa: BLE001 - an unreadable session lost everything
        return False
    if phase == "sweeps":
        if not shown:
            return True
        if not s.has("sweeps"):
            return False
        t = s.load_sweeps()["lidar_t"]
        return bool(np.isin(np.concatenate(shown), t).all())
    if phase == "calibration":
        started = [int(stage.split()[3].split("/")[0]) for tt, stage in events
                   if stage.startswith("moving to pose") and tt <= t_fault]
        done = max(started, default=1) - 1  # pose k is started only after pose k-1 was recorded
        if done == 0:
            return True
        return s.has("calibration_capture") and len(s.load_calibration_capture()["tcp_poses"]) >= done
    return True


def run(n_per_fault: int, seed: int, host: str, log=print, durations: dict | None = DURATIONS_S,
        deadline: float | None = None) -> dict:
    """`durations`: how long each phase runs without a fault (s); measured first if None.
    The fault's moment is uniform over the middle 80 % of it. `deadline` (time.time()): no
    round of the four faults is started that would end after it (the counts say how many ran)."""
    rng = np.random.default_rng(seed)
    rows = []
    with tempfile.TemporaryDirectory(prefix="echogui-faults-live-") as tmp:
        cell = Cell(host)
        try:
            if durations is None:
                durations = {}
                for phase in PHASES:
                    durations[phase] = _dry_run(cell, phase, Path(tmp))
                    cell.reset()
                    log(f"live: {phase} takes {durations[phase]:.1f} s without a fault")
            t_run = time.time()
            for k in range(n_per_fault):
                if deadline is not None and k and time.time() + (time.time() - t_run) / k > deadline:
                    log(f"live: the time budget ends the run after {k} rounds of {n_per_fault}")
                    break
                for fault in FAULTS:
                    phase = PHASES[(k + FAULTS.index(fault)) % len(PHASES)]
                    delay = float(rng.uniform(0.1, 0.9) * durations[phase])
                    try:
                        rows.append(trial(cell, fault, phase, delay, Path(tmp)))
                    except Exception as exc:  # noqa: BLE001 - the campaign's own failure: reported
                        rows.append({"fault": fault, "phase": phase, "error": f"{type(exc).__name__}: {exc}"})
                    cell.reset()
        finally:
            cell.close()
    return summarise(rows)


def _dry_run(cell: Cell, phase: str, workdir: Path) -> float | None:
    session = Session.create(workdir, "dry")
    t0 = time.monotonic()
    if phase == "calibration":
        capture.calibrate_capture(cell.robot, cell.lidar, cell.envelope, cell.poses, session, params=cell.cal)
    elif phase == "sweeps":
        capture.sweep_capture(cell.robot, cell.lidar, cell.envelope, cell.sweeps, session, params=PARAMS)
    else:
        motion.move_to_pose(cell.robot, cell.envelope, _precontact_target(), params=PARAMS)
    return time.monotonic() - t0


def summarise(rows) -> dict:
    table = {f: {"trials": 0, "late": 0, "hang": 0, "unresponsive": 0, "stop failed": 0, "not halted": 0,
                 "lost samples": 0, "unclear message": 0, "errors": 0} for f in FAULTS}
    examples = []
    for r in rows:
        t = table[r["fault"]]
        t["trials"] += 1
        if "error" in r:
            t["errors"] += 1
            examples.append(f"{r['fault']} during {r['phase']}: campaign error {r['error']}")
            continue
        t["late"] += r["late"]
        t["hang"] += r["hang"]
        t["unresponsive"] += not r["responsive"]
        t["stop failed"] += not r["stop_ok"]
        t["not halted"] += not r["halted"]
        t["lost samples"] += not r["kept"]
        t["unclear message"] += not r["message_ok"]
        bad = [k for k, v in (("hang", r["hang"]), ("unresponsive", not r["responsive"]), ("stop", not r["stop_ok"]),
                              ("not halted", not r["halted"]), ("lost", not r["kept"]),
                              ("message", not r["message_ok"])) if v]
        if bad and len(examples) < 12:
            examples.append(f"{r['fault']} during {r['phase']} at {r['delay_s']} s: {', '.join(bad)}: {r['message']}")
    tot = {k: sum(t[k] for t in table.values()) for k in next(iter(table.values()))}
    targets = {"live hangs": (tot["hang"], 0), "live unresponsive": (tot["unresponsive"], 0),
               "live STOP failures": (tot["stop failed"], 0), "live motions not halted": (tot["not halted"], 0),
               "live lost captured samples": (tot["lost samples"], 0),
               "live unclear messages": (tot["unclear message"], 0), "campaign errors (live)": (tot["errors"], 0)}
    return {"table": table, "examples": examples, "targets": targets, "rows": rows}


def report(res: dict) -> list[str]:
    cols = ("trials", "late", "hang", "unresponsive", "stop failed", "not halted", "lost samples", "unclear message")
    lines = [f"{'fault':20s} " + " ".join(f"{c:>12s}" for c in cols)]
    for f, t in res["table"].items():
        lines.append(f"{f:20s} " + " ".join(f"{t[c]:12d}" for c in cols))
    return lines + [f"  e.g. {e}" for e in res["examples"]]
