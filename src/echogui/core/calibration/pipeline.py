"""calibrate(): from a calibration capture to T_C_L with its uncertainty (paper, sec. II-B).

1. Pose diversity from the TCP poses alone (refuse before any fitting).
2. Per pose: sector and valid-return filter, seeded RANSAC line, least-squares refit; weak
   lines become outlier poses (stage "line").
3. Initialisation without a guess: multi-start on a line summary (see `solver`).
4. Robust Cauchy least squares over xi = (omega, t, v, d) on every inlier: the paper's
   point-to-plane residual, then (refine="range") the range residual. Poses whose
   point-to-plane RMS stands far above the others are removed as outlier poses (stage
   "plane": a line that is not on the board) and the fit is repeated.
5. The board's returns re-chosen by their consistency with the one fitted plane (see
   `selection`: the band around the plane, other surfaces set aside where they meet it,
   the board's edges trimmed), then solved again, `select_rounds` times (fewer once a round
   changes the selection by at most `select_converged_share`); a pose whose line
   was set aside may come back when enough of its returns lie on the plane.
6. Covariance and singular values at the solution; an ill-conditioned fit is refused.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core.calibration import solver as S
from echogui.core.calibration.diversity import (axis_spread_deg, check_pose_diversity,
                                                jacobian_findings, pairwise_rotation_deg)
from echogui.core.calibration.lines import PoseLine, fit_all_lines
from echogui.core.calibration.params import CalibrationParams
from echogui.core.calibration.result import CalibrationResult, utc_now
from echogui.core.calibration.selection import PoseSelection, select_all
from echogui.core.errors import DegenerateCalibrationError, InputError
from echogui.core.geometry import make_T


INIT_F_SCALE_M = 0.05


def _blas_limit(n: int | None):
    if n is None:
        return contextlib.nullcontext()
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: only speed depends on it
        return contextlib.nullcontext()
    return threadpool_limits(limits=n, user_api="blas")


def _summary_points(line: PoseLine, n: int) -> np.ndarray:
    """`n` points on the fitted line, spread over the inliers' extent: they carry the line's
    two constraints at a tiny fraction of the cost, for the multi-start."""
    nrm = line.normal
    u = np.array([-nrm[1], nrm[0]])
    s = line.points_L[:, :2] @ u
    ss = np.linspace(s.min(), s.max(), n)
    p2 = ss[:, None] * u - line.offset * nrm
    return np.column_stack([p2, np.zeros(n)])


def _xi_from_T(T: np.ndarray, prob: S.Problem) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    return S.start_from_rotation(T[:3, :3], prob, T[:3, 3])


def _initialise(lines: list[PoseLine], tcp: np.ndarray, params: CalibrationParams):
    summary = S.Problem.build(tcp[[ln.pose for ln in lines]],
                              [_summary_points(ln, params.init_points_per_pose) for ln in lines])
    # What a correct start leaves on the summary: the lines' own parameter noise.
    expected = float(np.median([ln.rms_m / np.sqrt(ln.n_inliers) for ln in lines]))
    accept = max(params.init_accept_factor * expected, 2e-4)
    starts = []
    if params.initial_T_C_L is not None:
        starts.append(("guess", _xi_from_T(params.initial_T_C_L, summary)))
    group = Rotation.create_group("O")
    for i in _spread_order(group):
        starts.append((f"O[{i}]", S.start_from_rotation(group[i].as_matrix(), summary)))
    tried = []
    best = None
    for name, xi0 in starts:
        # A wide Cauchy scale here: far from the solution the residuals are centimetres and
        # a millimetre scale would flatten the gradient (3x more evaluations, half the
        # starts lost); 5 cm still discounts a line from the floor or a wall.
        sol = S.solve(summary, xi0, INIT_F_SCALE_M, max_nfev=60, xtol=1e-8)
        r = S.residuals(sol.x, summary)
        per_pose = np.sqrt(np.bincount(summary.pose, r**2) / np.bincount(summary.pose))
        med = float(np.median(per_pose))
        tried.append({"start": name, "cost": float(sol.cost), "median_pose_rms_m": med})
        if best is None or sol.cost < best[0]:
            best = (float(sol.cost), sol.x, name, med)
        if med <= accept:
            break
    info = {"starts_tried": len(tried), "chosen_start": best[2], "summary_median_rms_m": best[3],
            "accept_rms_m": accept, "accepted_early": best[3] <= accept}
    return best[1], info


def _spread_order(group: Rotation) -> list[int]:
    """Farthest-point order of the group's rotations from the identity, so that the next
    start always lies in a different region of SO(3) than the ones tried."""
    mats = group.as_matrix()
    n = len(mats)
    ang = pairwise_rotation_deg(mats)
    ident = int(np.argmin(np.degrees(np.arccos(np.clip((np.trace(mats, axis1=1, axis2=2) - 1) / 2, -1, 1)))))
    order = [ident]
    dist = ang[ident].copy()
    while len(order) < n:
        j = int(np.argmax(np.where(np.isin(np.arange(n), order), -1.0, dist)))
        order.append(j)
        dist = np.minimum(dist, ang[j])
    return order


def _per_pose_rms(r: np.ndarray, pose: np.ndarray, K: int) -> np.ndarray:
    cnt = np.bincount(pose, minlength=K)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.sqrt(np.bincount(pose, r**2, minlength=K) / cnt)


def _solve_both(prob: S.Problem, xi: np.ndarray, params: CalibrationParams, step: str = "full"):
    """-> (solution, nfev). "full": the paper's objective, then (refine="range") the range
    residual; when the refinement follows, the first solve only needs to bring the estimate
    into the refinement's (narrow) basin. "seed": only that first solve (its solution seeds
    the selection rounds). "refine": xi is already in the basin (a solution on nearly the
    same returns), so only the refinement runs."""
    ranged = params.refine == "range"
    if step == "refine" and ranged:
        sol = S.solve(prob, xi, params.f_scale_m, mode="range")
        return sol, sol.nfev
    sol = S.solve(prob, xi, params.f_scale_m, xtol=1e-6 if ranged else 1e-10)
    nfev = sol.nfev
    if ranged and step == "full":
        sol = S.solve(prob, sol.x, params.f_scale_m, mode="range")
        nfev += sol.nfev
    return sol, nfev


def _plane_outliers(rms: np.ndarray, params: CalibrationParams):
    limit = max(params.outlier_pose_factor * float(np.median(rms)), params.outlier_pose_min_rms_m)
    return np.flatnonzero(rms > limit), limit


def _plane_reason(rms_m: float, limit_m: float, params: CalibrationParams, what: str = "board line") -> str:
    return (f"its {what} sits {1e3 * rms_m:.2f} mm RMS off the fitted plane, over "
            f"{1e3 * limit_m:.2f} mm ({params.outlier_pose_factor:g} x the median pose): not "
            "the board (another surface in the sector) or a wrong robot pose")


def _select_rounds(capture, tcp, xi, lines, params, check_used):
    """Step 5: select -> solve rounds from the solution xi on the lines. -> (xi, used,
    selections, excluded {pose: reason}, sol, prob, nfev, report, other surfaces)."""
    pool = [ln.pose for ln in lines if ln.n_sector >= params.min_line_inliers]
    excluded: dict[int, str] = {}
    scales: dict[int, float] = {}
    nfev = 0
    sol = prob = report = None
    used: list[int] = []
    sel: dict[int, PoseSelection] = {}
    prev = None
    rounds = params.select_rounds + params.max_outlier_rounds
    for round_ in range(rounds):
        R, t, _, _, n, d = S.unpack(xi)
        sel, planes = select_all(capture, tcp, make_T(R, t), n, d, [k for k in pool if k not in excluded],
                                 scales, params)
        scales = {k: s.scale_m for k, s in sel.items()}
        used = [k for k in sel if sel[k].n_used >= params.min_line_inliers]
        report = check_used("returns on the board plane", used)
        prob = S.Problem.build(tcp[used], [sel[k].points_L for k in used])
        sol, nf = _solve_both(prob, xi, params, "refine")
        nfev += nf
        xi = sol.x
        rms = _per_pose_rms(S.residuals(xi, prob), prob.pose, len(used))
        bad, limit = _plane_outliers(rms, params)
        signature = np.sort(np.concatenate([sel[k].sample_index for k in used]))
        settled = prev is not None and (np.setxor1d(signature, prev, assume_unique=True).size
                                        <= params.select_converged_share * signature.size)
        if round_ + 1 == rounds or (bad.size == 0 and (settled or round_ + 1 >= params.select_rounds)):
            break
        for i in bad:
            excluded[used[i]] = _plane_reason(rms[i], limit, params, "board returns")
        prev = signature if bad.size == 0 else None
    surfaces = [{"normal_B": sf.n.tolist(), "offset_m": float(sf.d), "poses": sf.n_poses,
                 "fold": sf.fold is not None} for sf in planes]
    return xi, used, sel, excluded, sol, prob, nfev, report, surfaces


def _refuse(report_or_findings, prefix: str = "") -> DegenerateCalibrationError:
    msg = report_or_findings.message() if hasattr(report_or_findings, "message") else report_or_findings
    return DegenerateCalibrationError(f"degenerate calibration pose set: {prefix}{msg}")


def calibrate(capture: dict, params: CalibrationParams | None = None,
              created_utc: str | None = None) -> CalibrationResult:
    """Estimate T_C_L and the board plane from a calibration capture (contract layout).

    Raises DegenerateCalibrationError when the poses cannot determine the extrinsic (the
    message names what is missing and which poses to add), InputError when no pose yields
    a usable board line.
    """
    params = params or CalibrationParams()
    t_start = time.perf_counter()
    tcp = np.asarray(capture["tcp_poses"], dtype=float)
    K = len(tcp)
    nominal = None if params.nominal_T_C_L is None else np.asarray(params.nominal_T_C_L, dtype=float)

    pre = check_pose_diversity(tcp, params, nominal)
    if not pre.ok:
        raise _refuse(pre)

    t0 = time.perf_counter()
    lines = fit_all_lines(capture, params)
    t_lines = time.perf_counter() - t0
    outliers = [{"pose": ln.pose, "stage": "line", "reason": ln.reason} for ln in lines if not ln.ok]
    used = [ln.pose for ln in lines if ln.ok]
    if not used:
        raise InputError("no pose gave a usable board line: " + lines[0].reason)

    checked: dict = {tuple(range(K)): pre}

    def check_used(stage: str, poses=None):
        poses = used if poses is None else poses
        key = tuple(poses)
        if key in checked:  # the select rounds ask again for the same poses
            return checked[key]
        rep = check_pose_diversity(tcp[poses], params, nominal)
        checked[key] = rep
        if not rep.ok:
            aside = [k for k in range(K) if k not in set(poses)]
            raise _refuse(rep, f"after setting aside {len(aside)} pose(s) whose {stage} failed "
                               f"({', '.join(str(k) for k in aside)}): ")
        return rep

    report = check_used("board line") if outliers else pre

    with _blas_limit(params.blas_threads):
        t0 = time.perf_counter()
        xi, init_info = _initialise([lines[k] for k in used], tcp, params)
        t_init = time.perf_counter() - t0
        t0 = time.perf_counter()
        nfev = 0
        for round_ in range(params.max_outlier_rounds + 1):
            prob = S.Problem.build(tcp[used], [lines[k].points_L for k in used])
            # With the selection to follow, the lines' solution only seeds it.
            sol, nf = _solve_both(prob, xi, params, "seed" if params.select_rounds else "full")
            nfev += nf
            xi = sol.x
            rms = _per_pose_rms(S.residuals(xi, prob), prob.pose, len(used))
            bad, limit = _plane_outliers(rms, params)
            if bad.size == 0 or round_ == params.max_outlier_rounds:
                break
            for i in bad:
                outliers.append({"pose": used[i], "stage": "plane",
                                 "reason": _plane_reason(rms[i], limit, params)})
            used = [k for i, k in enumerate(used) if i not in set(bad.tolist())]
            report = check_used("line or fit")
        selections: dict[int, PoseSelection] = {}
        surfaces: list[dict] = []
        if params.select_rounds > 0:
            xi, used, selections, excluded, sol, prob, nf, report, surfaces = _select_rounds(
                capture, tcp, xi, lines, params, check_used)
            nfev += nf
            outliers = _final_outliers(lines, used, selections, excluded, outliers, params)
        cov9, sv, weak = S.covariance(xi, prob, params.f_scale_m, params.refine, params.covariance)
        t_solve = time.perf_counter() - t0

    sigma = np.sqrt(np.clip(np.diag(cov9), 0.0, None))
    sigma_r_deg = np.degrees(sigma[0:3])
    sigma_t = sigma[3:6]
    post, advice = jacobian_findings(sv, weak, sigma_t, sigma_r_deg, params, S.MINIMAL_NAMES)
    R, t, _, _, n, d = S.unpack(xi)
    # Report the board normal pointing at the LiDAR (a fixed sign makes files comparable).
    origins = np.einsum("kij,j->ki", tcp[used, :3, :3], t) + tcp[used, :3, 3]
    if np.mean(origins @ n + d) < 0:
        n, d = -n, -d
        xi = np.concatenate([xi[:6], -xi[6:10]])  # same plane; residual signs follow n
    # Geometry of the lines actually used, for the report.
    plane_normals = np.einsum("kij,j->ki", tcp[used, :3, :3], R[:, 2])
    line_dirs = np.stack([tcp[k, :3, :3] @ R @ np.r_[-lines[k].normal[1], lines[k].normal[0], 0.0]
                          for k in used])
    degeneracy = report.to_dict()
    degeneracy.update({
        "ok": not post,
        "findings": list(report.findings) + post,
        "advice": list(report.advice) + advice,
        "scan_plane_spread_deg": axis_spread_deg(plane_normals),
        "line_direction_spread_deg": axis_spread_deg(line_dirs),
        "jacobian_singular_values": sv.tolist(),
        "condition_number": float(sv[0] / max(sv[-1], 1e-300)),
        "weakest_direction": {name: float(v) for name, v in zip(S.MINIMAL_NAMES, weak)},
    })
    if post:
        raise _refuse("; ".join(post) + ". To fix: " + "; ".join(advice))

    # Point-to-plane residuals of every pose's returns at the solution (outlier poses too,
    # for the bars): the selected board returns where there are any, else the line's inliers.
    shown = {k: (selections[k].points_L, selections[k].sample_index) for k in used if k in selections}
    for ln in lines:
        if ln.ok and ln.pose not in shown:
            shown[ln.pose] = (ln.points_L, ln.sample_index)
    for k, s_ in selections.items():
        if k not in shown and s_.n_used:
            shown[k] = (s_.points_L, s_.sample_index)
    order = sorted(shown)
    full = S.Problem.build(tcp[order], [shown[k][0] for k in order])
    r_all = S.residuals(xi, full)
    rms_all = _per_pose_rms(r_all, full.pose, len(order))
    per_pose = [None] * K
    for i, k in enumerate(order):
        per_pose[k] = float(rms_all[i])
    pose_of = np.array(order)[full.pose]
    sample_of = np.concatenate([shown[k][1] for k in order])
    in_use = np.isin(pose_of, used)
    residuals = r_all[in_use]
    pose_inliers = [selections[k].n_used if k in selections else ln.n_inliers for k, ln in enumerate(lines)]
    T = make_T(R, t)
    return CalibrationResult(
        T_C_L=T,
        rotvec_rad=Rotation.from_matrix(R).as_rotvec(),
        translation_m=t.copy(),
        plane_normal_B=n,
        plane_offset_m=float(d),
        per_pose_rms_m=per_pose,
        overall_rms_m=float(np.sqrt(np.mean(residuals**2))),
        sigma_translation_m=sigma_t,
        sigma_rotation_deg=sigma_r_deg,
        n_poses_used=len(used),
        n_inliers=int(residuals.size),
        degeneracy=degeneracy,
        created_utc=created_utc or utc_now(),
        residuals_m=residuals,
        residual_pose=pose_of[in_use],
        residual_sample=sample_of[in_use],
        pose_inliers=pose_inliers,
        sample_selection=[selections[k].to_dict() if k in selections else None for k in range(K)],
        pose_used=[k in set(used) for k in range(K)],
        outlier_poses=sorted(o["pose"] for o in outliers),
        outlier_details=sorted(outliers, key=lambda o: o["pose"]),
        covariance=cov9[:6, :6],
        solver={"objective": "cauchy point-to-plane" + (" then range" if params.refine == "range" else ""),
                "sample_selection": "consistent with the board plane" if selections else "ransac lines",
                "other_surfaces": surfaces,
                "f_scale_m": params.f_scale_m, "covariance": params.covariance,
                "initialisation": init_info, "nfev": int(nfev), "status": int(sol.status),
                "message": str(sol.message)},
        params=params.to_dict(),
        timings={"lines_s": t_lines, "init_s": t_init, "solve_s": t_solve,
                 "total_s": time.perf_counter() - t_start},
    )


def _final_outliers(lines: list[PoseLine], used: list[int], selections: dict, excluded: dict,
                    first: list[dict], params: CalibrationParams) -> list[dict]:
    """Why each pose left out of the final solve is out, the most telling reason first: its
    returns' RMS off the plane (select rounds), why its line failed or sat off the plane
    (the first solve: `first`), or too few of its returns on the plane."""
    earlier = {o["pose"]: o for o in first}
    out = []
    for ln in lines:
        k = ln.pose
        if k in used:
            continue
        if k in excluded:
            out.append({"pose": k, "stage": "plane", "reason": excluded[k]})
        elif k in earlier:
            out.append(earlier[k])
        else:
            s_ = selections.get(k)
            n_on, n_all = (s_.n_used, s_.n_sector) if s_ is not None else (0, ln.n_sector)
            out.append({"pose": k, "stage": "plane", "reason": (
                f"only {n_on} of its {n_all} sector returns lie on the board plane "
                f"(need {params.min_line_inliers}): another surface in the sector, or a wrong robot pose")})
    return out
