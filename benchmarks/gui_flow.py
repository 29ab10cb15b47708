"""Wall time of one examination in the operator app, launch to the pose shown, on the simulated world.

    python benchmarks/gui_flow.py [--calibration both|fresh|stored] [--sweep-speed-mm-s 0]
                                  [--transfer-speed-mm-s 0] [--revolutions 0] [--move] [--json OUT.json]

Re-runs itself under xvfb-run when there is no X display. Drives the real window the way the
operator does (buttons, the wizard's Next), with the real world process and the real drivers,
the warm estimator started at launch as `echogui` starts it:
Connect → Calibrate → Sweeps (plan, run) → Estimate → Review shows the pose (and, with
--move, the move to the pre-contact pose). `--calibration fresh`: a full calibration (the
fast plan, accepted); `stored`: the quick check of the calibration a previous run left in
the same settings (`--settings-dir`), reused when it passes (a full calibration when not);
`both` (the default): a fresh run, then a stored run in a new process, as two launches of the
app on the same PC. It prints where the time goes, from the tasks' own progress stages as the
window received them:
  launch (imports + window), world start, connect (LiDAR + robot), calibration moves,
  calibration recording (dwell + LiDAR revolutions), solve, the quick check, sweep transfers,
  sweeping, reconstruction, estimate (per stage; click → pose shown), and the operator-side
  gaps between steps.
Targets (issue 14): launch → pose shown <= 45 s with a fresh calibration, <= 30 s with a
stored one that passes the quick check. Exit status 1 if missed. Speeds of 0 = the defaults
(the app's settings for sweeps, core.planning.BEDSIDE_SWEEP_SPEED_M_S; devices.acquisition's
AcquisitionParams for transfers); the values used are printed under "settings". The
machine's load matters (the world, the app and the estimate share its cores): the 1-minute
load average at the start and at the end is printed.
"""

from __future__ import annotations

import time

T_PROCESS = time.monotonic()  # before Qt and the app are imported: "launch"

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from collections import defaultdict  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from screenshots import reexec_under_xvfb  # noqa: E402

TARGETS_S = {"fresh": 45.0, "stored": 30.0}

# progress stage text -> the bucket it is reported in
BUCKETS = [
    (r"^starting the simulated world", "world start"),
    (r"^(opening the LiDAR|connecting the robot)", "connect (LiDAR + robot)"),
    (r"^planning the (poses|tour)", "calibration: planning"),
    (r"^moving to pose", "calibration: moves"),
    (r"^recording pose", "calibration: dwell + recording"),
    (r"^(calibration capture complete|solving|sigma target met)", "calibration: solve"),
    (r"^planning the check poses", "quick check: planning"),
    (r"^checking", "quick check: verdict"),
    (r"^moving to the start of sweep", "sweeps: transfers"),
    (r"^sweep \d", "sweeps: sweeping"),
    (r"^(sweeps complete|reconstructing)", "sweeps: save + reconstruct"),
    (r"^moving", "move to pre-contact"),
]


class StageClock:
    """Time between consecutive progress stages of one task, summed by bucket."""

    def __init__(self, prefix: str):
        self.prefix = prefix
        self.stage = None
        self.t = None
        self.buckets: dict[str, float] = defaultdict(float)

    def bucket(self, stage: str) -> str:
        for pat, name in BUCKETS:
            if re.search(pat, stage):
                return name
        return f"{self.prefix}: {stage}"

    def on_progress(self, stage: str, _fraction: float) -> None:
        now = time.monotonic()
        if stage == self.stage:
            return
        self.close(now)
        self.stage, self.t = stage, now

    def close(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        if self.stage is not None:
            self.buckets[self.bucket(self.stage)] += now - self.t
        self.stage = None


def effective_settings(settings) -> dict:
    """The speeds and counts the run used (a 0 in the settings is the acquisition default)."""
    p = settings.acquisition_params()
    return {"sweep_speed_mm_s": settings.sweep_speed_mm_s,
            "transfer_speed_mm_s": round(1000 * p.move_speed_m_s, 1),
            "transfer_acc_mm_s2": round(1000 * p.move_acc_m_s2, 1),
            "joint_speed_rad_s": p.joint_speed_rad_s,
            "calibration_revolutions": p.revolutions_per_pose,
            "settle_s": p.settle_s,
            "explicit": {"transfer_speed_mm_s": settings.transfer_speed_mm_s or "default",
                         "transfer_acc_mm_s2": settings.transfer_acc_mm_s2 or "default",
                         "calibration_revolutions": int(settings.calibration_revolutions) or "default"}}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sweep-speed-mm-s", type=float, default=0.0, help="0: the app's default setting")
    p.add_argument("--transfer-speed-mm-s", type=float, default=0.0, help="0: devices.acquisition's default")
    p.add_argument("--transfer-acc-mm-s2", type=float, default=0.0, help="0: devices.acquisition's default")
    p.add_argument("--revolutions", type=int, default=0, help="LiDAR revolutions a calibration pose; 0: default")
    p.add_argument("--move", action="store_true", help="also confirm the move to the pre-contact pose")
    p.add_argument("--calibration", choices=("both", "fresh", "stored"), default="both")
    p.add_argument("--settings-dir", help="QSettings folder (kept): where 'stored' finds the last calibration")
    p.add_argument("--timeout-s", type=float, default=900.0)
    p.add_argument("--json", help="write the numbers here")
    args = p.parse_args(argv)
    if args.calibration == "both":
        return both(args)
    reexec_under_xvfb()
    from echogui.workflow.estimator_service import EstimatorService

    estimator = EstimatorService().start()  # as echogui's launch does: before Qt and the window

    load_at_start = os.getloadavg()[0]
    tmp = Path(tempfile.mkdtemp(prefix="echogui-flow-"))
    from PySide6.QtCore import QSettings
    from PySide6.QtWidgets import QApplication

    settings_dir = Path(args.settings_dir) if args.settings_dir else tmp / "settings"
    QSettings.setPath(QSettings.IniFormat, QSettings.UserScope, str(settings_dir))
    app = QApplication.instance() or QApplication(sys.argv[:1])
    from echogui.gui.main_window import MainWindow
    from echogui.gui.settings import load_settings, save_settings

    settings = load_settings()
    if not args.settings_dir:
        settings.sessions_dir = str(tmp / "sessions")
    elif not settings.sessions_dir.startswith(str(settings_dir)):
        settings.sessions_dir = str(settings_dir / "sessions")  # kept with the settings (the stored run reads it)
    if args.sweep_speed_mm_s > 0:
        settings.sweep_speed_mm_s = args.sweep_speed_mm_s
    settings.transfer_speed_mm_s = args.transfer_speed_mm_s
    settings.transfer_acc_mm_s2 = args.transfer_acc_mm_s2
    settings.calibration_revolutions = float(args.revolutions)
    w = MainWindow(settings, estimator=estimator)
    w.show()
    app.processEvents()
    marks: dict[str, float] = {"window shown": time.monotonic()}
    c, wz = w.controller, w.wizard
    clocks = {name: StageClock(name) for name in ("connect", "calibrate", "sweeps", "estimate", "review")}
    w.pages["connect"]._connect_runner.progress.connect(clocks["connect"].on_progress)
    w.pages["calibrate"]._runner.progress.connect(clocks["calibrate"].on_progress)
    w.pages["calibrate"]._check_runner.progress.connect(clocks["calibrate"].on_progress)
    w.pages["sweeps"]._sweep_runner.progress.connect(clocks["sweeps"].on_progress)
    w.pages["estimate"]._runner.progress.connect(clocks["estimate"].on_progress)
    w.pages["review"]._runner.progress.connect(clocks["review"].on_progress)
    deadline = time.monotonic() + args.timeout_s

    def wait(cond, what: str) -> None:
        while not cond():
            if time.monotonic() > deadline:
                raise TimeoutError(f"timed out waiting for {what}")
            app.processEvents()
            time.sleep(0.005)

    def fail(step: str) -> bool:
        return step in c.failures

    result = {"ok": False}
    try:
        w.pages["connect"].connect_button.click()
        wait(lambda: c.connected or fail("connect"), "connect")
        clocks["connect"].close()
        if not c.connected:
            raise RuntimeError(f"connect failed: {c.failures}")
        marks["connected"] = time.monotonic()

        assert wz.next()
        cal = w.pages["calibrate"]
        cal.board_placed.setChecked(True)
        checked = False
        if args.calibration == "stored":
            if not cal.check_button.isEnabled():
                raise RuntimeError("no stored calibration to check (run --calibration fresh first with "
                                   "the same --settings-dir)")
            cal.check_button.click()
            wait(lambda: cal.last_check is not None or fail("calibrate"), "quick check")
            if cal.last_check is None:
                raise RuntimeError(f"quick check failed to run: {c.failures}")
            checked = cal.last_check.passed
            result["quick_check"] = {"passed": checked, "offset_mm": round(1000 * cal.last_check.offset_m, 3),
                                     "reason": cal.last_check.reason}
            marks["checked"] = time.monotonic()
        if not checked:
            cal.run_button.click()
            wait(lambda: cal.pending is not None or fail("calibrate"), "calibration")
            clocks["calibrate"].close()
            if cal.pending is None:
                raise RuntimeError(f"calibration failed: {c.failures}")
            result["calibration_rms_mm"] = round(1000 * cal.pending.overall_rms_m, 3)
            result["calibration_poses"] = int(len(c.calibration_capture["tcp_poses"]))
            result["calibration_sigma_t_mm"] = [round(1000 * v, 3) for v in cal.pending.sigma_translation_m]
            result["calibration_sigma_r_deg"] = [round(float(v), 4) for v in cal.pending.sigma_rotation_deg]
            cal.accept_button.click()
        clocks["calibrate"].close()
        marks["calibrated"] = time.monotonic()

        assert wz.next()
        sw = w.pages["sweeps"]
        t_plan = time.monotonic()
        sw.plan_button.click()
        wait(lambda: sw.plan is not None or not sw.busy and "failed" in sw.verdict.text(), "sweep plan")
        marks_plan = time.monotonic() - t_plan
        if sw.plan is None or not all(ok for ok, _ in sw.plan.verdicts):
            raise RuntimeError(f"sweep plan refused: {sw.verdict.text()}")
        sw.start_button.click()
        wait(lambda: (c.raw_cloud is not None and not sw.busy) or fail("sweeps"), "sweeps")
        clocks["sweeps"].close()
        if c.raw_cloud is None:
            raise RuntimeError(f"sweeps failed: {c.failures}")
        result["raw_points"] = int(len(c.raw_cloud.points))
        result["sweeps_complete"] = bool(c.sweeps_complete)
        marks["swept"] = time.monotonic()

        assert wz.next()  # marker is locked (evaluation mode off) and jumped over
        est = w.pages["estimate"]
        t_click = time.monotonic()
        est.run_button.click()
        wait(lambda: (c.pose is not None and not est.busy) or fail("estimate"), "estimate")
        clocks["estimate"].close()
        if c.pose is None:
            raise RuntimeError(f"estimate failed: {c.failures}")
        assert wz.next() and wz.current_step == "review"
        app.processEvents()
        marks["pose shown"] = time.monotonic()
        r = c.estimate_result
        result["estimate_click_to_pose_s"] = round(marks["pose shown"] - t_click, 2)
        result["estimate_compute_s"] = round(float(r.timings.get("total_s", float("nan"))), 2)
        result["estimator_warm"] = estimator.ready_info is not None
        result.update(template=c.pose.get("template"), fitness=c.pose.get("fitness"))
        if args.move:
            rv = w.pages["review"]
            rv.move_button.click()  # plans first (the path is shown), then asks
            wait(lambda: rv.confirm_box is not None or fail("review"), "the planned path")
            rv.confirm_button.click()
            wait(lambda: c.moved_to_precontact or fail("review"), "move")
            clocks["review"].close()
            marks["at pre-contact"] = time.monotonic()
        result["ok"] = True
    except Exception as exc:
        result["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        if args.settings_dir:
            save_settings(settings)  # the last calibration, for a stored run
        w.close()
        shutil.rmtree(tmp, ignore_errors=True)

    buckets: dict[str, float] = {"launch (imports + window)": marks["window shown"] - T_PROCESS}
    for cl in clocks.values():
        for k, v in cl.buckets.items():
            buckets[k] = buckets.get(k, 0.0) + v
    if "calibrated" in marks:
        buckets["sweeps: plan"] = marks_plan if "swept" in marks else 0.0
    total = (marks.get("pose shown", time.monotonic()) - T_PROCESS)
    accounted = sum(v for k, v in buckets.items() if k != "move to pre-contact")
    buckets["gaps (GUI between steps, result hand-over)"] = max(0.0, total - accounted)
    result.update({
        "calibration": args.calibration,
        "launch_to_pose_s": round(total, 1) if "pose shown" in marks else None,
        "target_s": TARGETS_S[args.calibration],
        "breakdown_s": {k: round(v, 2) for k, v in sorted(buckets.items(), key=lambda kv: -kv[1])},
        "settings": effective_settings(settings),
        "loadavg_1min_at_start": round(load_at_start, 2),
        "loadavg_1min_at_end": round(os.getloadavg()[0], 2),
        "cpus": os.cpu_count(),
    })
    result["pass"] = bool(result["ok"] and result["launch_to_pose_s"] is not None
                          and result["launch_to_pose_s"] <= TARGETS_S[args.calibration])
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0 if result["pass"] else 1


def both(args) -> int:
    """A fresh run, then a stored run on the same settings, each a launch of its own."""
    keep = args.settings_dir or tempfile.mkdtemp(prefix="echogui-flow-settings-")
    rest = ["--sweep-speed-mm-s", str(args.sweep_speed_mm_s), "--transfer-speed-mm-s", str(args.transfer_speed_mm_s),
            "--transfer-acc-mm-s2", str(args.transfer_acc_mm_s2), "--revolutions", str(args.revolutions),
            "--timeout-s", str(args.timeout_s)] + (["--move"] if args.move else [])
    out = {}
    for kind in ("fresh", "stored"):
        js = Path(keep) / f"{kind}.json"
        subprocess.call([sys.executable, __file__, *rest, "--calibration", kind, "--settings-dir", keep,
                         "--json", str(js)])
        out[kind] = json.loads(js.read_text()) if js.is_file() else {"ok": False, "error": "no result"}
    summary = {k: {"launch_to_pose_s": v.get("launch_to_pose_s"), "target_s": TARGETS_S[k], "pass": v.get("pass"),
                   "estimate_click_to_pose_s": v.get("estimate_click_to_pose_s"),
                   "quick_check": v.get("quick_check")} for k, v in out.items()}
    print(json.dumps({"summary": summary}, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "runs": out}, indent=2) + "\n")
    if not args.settings_dir:
        shutil.rmtree(keep, ignore_errors=True)
    return 0 if all(v.get("pass") for v in out.values()) else 1


if __name__ == "__main__":
    raise SystemExit(main())
