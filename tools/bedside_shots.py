"""Screenshots of the robot in the 3D view, the planned paths with the arm's swept envelope, the
manual fallback and the examination report, saved to docs/screenshots/bedside/.

    python tools/bedside_shots.py [--out docs/screenshots/bedside]

Re-runs itself under xvfb-run when there is no X display. The real app on the simulated world:
Connect (the arm drawn at its joint angles), a stored calibration reused, the sweeps planned
(the arm's envelope over each sweep, green = approved) and run, the target picked by hand on
the scan (the manual fallback, no estimate), Review (the manual pose), Move (the planned path
and its envelope before the confirmation), the arm at the pre-contact pose; then the
session's report, its pages rendered to PNG by PDFium. Settings go to a temporary folder.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))
from screenshots import Shooter, app_settings, offline_calibration, reexec_under_xvfb, show_window  # noqa: E402


def approachable_target(c, pts, aim):
    """The scan point nearest `aim` whose pre-contact pose the gate approves a path to (what an
    operator does after a refusal: pick again, a little aside)."""
    from echogui.workflow.manual import manual_pose
    from echogui.workflow.move import approach_envelope
    from echogui.workflow.preview import preview_move

    env = approach_envelope(c.devices.envelope, c.surface_points())
    order = np.argsort(np.linalg.norm(pts[:, :2] - aim[:2], axis=1))
    tried = 0
    for i in order[::25]:
        pose = manual_pose(c.surface_points(), pts[i], standoff_m=c.settings.standoff_mm / 1000.0)
        T = np.asarray(pose["precontact_pose"])
        if not env.check_pose(T).ok:
            continue
        tried += 1
        if preview_move(c.devices, T, surface_points=c.surface_points()).approved or tried > 60:
            return pts[i]
    return pts[order[0]]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(REPO / "docs" / "screenshots" / "bedside"))
    args = p.parse_args(argv)
    reexec_under_xvfb()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("*.png"):
        old.unlink()
    tmp = Path(tempfile.mkdtemp(prefix="echogui-bedside-shots-"))
    app, settings = app_settings(tmp)
    settings.last_calibration = str(offline_calibration(tmp))
    w = show_window(settings)
    sh = Shooter(app, w, out)
    c, wz, v = w.controller, w.wizard, w.viewport
    try:
        sh.pump(0.5)
        w.pages["connect"].connect_button.click()
        sh.wait(lambda: c.connected or "connect" in c.failures, 90, "connect")
        sh.wait(lambda: v.has_layer("robot"), 10, "the arm drawn")
        v.focus_on(np.array([[0.0, 0.0, 0.0], [0.3, 0.5, 0.5], [-0.2, 0.6, -0.2]]), radius_m=0.45)
        sh.shot("connected-robot")
        assert wz.go_to("calibrate")
        w.pages["calibrate"].reuse_button.click()
        assert wz.go_to("sweeps")
        sw = w.pages["sweeps"]
        sw.plan_button.click()
        sh.wait(lambda: sw.plan is not None or not sw.busy, 60, "sweep plan")
        sh.shot("sweeps-planned-envelope")
        sw.start_button.click()
        sh.wait(lambda: v.live_point_count > 6000 or not sw.busy, 300, "live points")
        sh.shot("sweeps-live-robot")
        sh.wait(lambda: not sw.busy, 600, "sweeps")
        if c.raw_cloud is None:
            raise RuntimeError(f"sweeps failed: {c.failures}")
        assert wz.go_to("estimate")
        est = w.pages["estimate"]
        est.manual.pick_button.click()
        pts = c.raw_points
        # the operator's click: where the apex beat lies on an adult, 9 cm left of the midline and
        # 4 cm below the chest's middle (the scan point under it, seen from above)
        from echogui.core.planning import chest_region

        region = chest_region(c.devices.layout)
        aim = region.center_B + 0.09 * region.left_axis - 0.04 * region.head_axis
        target = pts[np.argmin(np.linalg.norm(pts[:, :2] - aim[:2], axis=1))]
        v.plotter.view_xy()
        v.focus_on(pts, direction=(0.0, -0.35, 1.0))
        v.render_immediately()
        v.pick_at_display(*v.world_to_display(target))
        if c.pose is None:
            raise RuntimeError("the manual pick made no pose")
        assert wz.go_to("review")
        sh.shot("review-manual-pose")
        rv = w.pages["review"]
        rv.move_button.click()
        sh.wait(lambda: rv.confirm_box is not None or (not rv.busy and rv.preview is not None), 60, "the plan")
        sh.pump(0.5)
        if rv.confirm_box is None:  # refused: the path drawn red, the gate's reasons shown
            sh.shot("review-plan-refused", screen=True)
            for box in list(w.error_boxes):
                box.done(0)
            # a target the gate accepts the approach to: the operator picks again, nearby
            target = approachable_target(c, pts, aim)
            assert wz.go_to("estimate")
            est.manual.pick_button.click()
            v.plotter.view_xy()
            v.focus_on(pts, direction=(0.0, -0.35, 1.0))
            v.render_immediately()
            v.pick_at_display(*v.world_to_display(target))
            assert wz.go_to("review")
            rv.preview = None
            rv.move_button.click()
            sh.wait(lambda: rv.confirm_box is not None or (not rv.busy and rv.preview is not None), 60, "the plan")
            sh.pump(0.5)
        sh.shot("review-planned-path", screen=True)
        if rv.confirm_box is not None:
            rv.confirm_button.click()
            sh.wait(lambda: c.moved_to_precontact or "review" in c.failures, 180, "move")
            sh.pump(1.0)
            sh.shot("review-at-precontact-robot")
        pdf = tmp / "report.pdf"
        w.export_report(pdf)
        sh.wait(lambda: pdf.exists() or "failed" in w.statusBar().currentMessage(), 180, "the report")
        import pypdfium2 as pdfium

        doc = pdfium.PdfDocument(str(pdf))
        for i in range(len(doc)):
            sh.n += 1
            path = out / f"{sh.n:02d}-report-page{i + 1}.png"
            doc[i].render(scale=1.3).to_pil().save(path)
            print(f"saved {path.relative_to(REPO) if path.is_relative_to(REPO) else path}", flush=True)
        doc.close()
    finally:
        w.close()
        sh.pump(0.2)
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
