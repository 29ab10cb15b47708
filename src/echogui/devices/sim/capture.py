"""Offline simulated captures in the contract's formats, with their ground truth.

`simulate_calibration` has the robot visit the planned calibration poses over the board (the
plan uses what the app knows: the nominal mount and the nominal board pose), settle, and
record about ten revolutions at each; `simulate_sweeps` runs the two planned sweeps over
the left chest. Both run the same timeline the acquisition code runs on the hardware (moves
with trapezoidal profiles, settle dwells, recording windows, the robot's 500 Hz state stream)
and ray-cast every LiDAR sample from the LiDAR's true pose at its emission time,
T_B_L(t) = T_B_C(t) @ TRUE_T_C_L.

`write_capture` writes CAPTURE.npz (deterministically: same seed, same bytes) and
CAPTURE.truth.json beside it: the true T_C_L, the true board plane, the patient placement,
the PMI and its normal in {B}, the planned poses and paths, the sensor model. For sweeps,
CAPTURE.truth.ply holds noise-free points of the body's visible front surface in {B} for
`echogui evaluate-surface`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from echogui.core import calibration_planning, planning
from echogui.core.geometry import SECTOR_DEG, make_T, transform_points
from echogui.core.io import save_npz_atomic, write_cloud_ply, write_json_atomic
from echogui.core.sweep_capture import SweepCapture
from echogui.devices.sim import mount
from echogui.devices.sim.motion import plan_trajectory
from echogui.devices.sim.scene import build_scene, patient_placement, standin_phantom
from echogui.devices.sim.sensor import C1Model, C1Sensor

T_START_S = 100.0  # captures start at an arbitrary clock value, as host monotonic time does


@dataclass
class SimOptions:
    phantom: str | None = "standin"   # a core.phantoms name, "standin", or None (empty bed)
    seed: int = 0
    layout: planning.WorkcellLayout = field(default_factory=lambda: planning.DEFAULT_LAYOUT)
    model: C1Model = field(default_factory=C1Model)
    T_C_L_true: np.ndarray = field(default_factory=lambda: mount.TRUE_T_C_L.copy())
    patient_shift_m: tuple = (0.0, 0.0)
    patient_yaw_deg: float = 0.0
    board_shift_m: tuple = (0.0, 0.0)   # true board vs where the plan thinks it is
    board_tilt_deg: tuple = (0.0, 0.0)  # about board x, board y
    lidar_latency_s: float = 0.0        # host time stamp = emission + latency
    robot_noise_m: float = 0.0          # sigma of the reported TCP position (kinematic error)
    # calibration
    # > 0: the clutter set-up: the board leans this many degrees (its long side rising) on a
    # side table larger than the board, so the table top and the floor share the sector.
    # 0: the board lies flat on a table smaller than it (nothing else in the sector).
    board_lean_deg: float = 0.0
    # "planned": core.calibration_planning.calibration_poses (the whole sector on the board); "taught":
    # poses as an operator teaches them by hand (see `taught_calibration_poses`).
    pose_design: str = "planned"
    n_poses: int = 20
    standoff_m: tuple | None = None
    revolutions: float = 10.0  # 1 s a pose, as the app records (see benchmarks/calibration.py)
    settle_s: float = 0.25
    move_speed_m_s: float = 0.10
    move_acc_m_s2: float = 0.25
    # sweeps
    speed_m_s: float = 0.05
    sweep_acc_m_s2: float = 0.10
    clearance_m: float = 0.10
    tilts_deg: tuple = (12.0, -12.0)
    lateral_offsets_m: tuple = (0.07, 0.10)
    # a widened patient (devices/sim/patient.py) instead of `phantom` at the bed marks (then
    # phantom, patient_shift_m and patient_yaw_deg are ignored: the spec has its placement),
    # and sweeps aimed by a SweepSpec (devices/sim/sweep_aim.py) instead of speed, clearance,
    # tilts and lateral offsets above
    patient: object = None              # PatientSpec | None
    sweep: object = None                # SweepSpec | None
    # the sweeps as planned elsewhere (core.planning.SweepPath list: e.g. the first look's pass,
    # or sweeps over a chest it found), run as they are instead of `sweep` or the planner's
    paths: object = None


def _phantom(opts: SimOptions):
    if opts.phantom is None:
        return None
    if opts.phantom == "standin":
        return standin_phantom()
    from echogui.core.phantoms import load_phantom

    return load_phantom(opts.phantom)


def _scene(opts: SimOptions, board_T_B: np.ndarray):
    """(phantom or None, T_B_P, scene, realised patient or None) for the options."""
    if opts.patient is None:
        ph = _phantom(opts)
        T_B_P = patient_placement(opts.layout, opts.patient_shift_m, opts.patient_yaw_deg)
        scene = build_scene(ph, with_bed=True, with_board=True, board_T_B=board_T_B, patient_T_B=T_B_P,
                            layout=opts.layout)
        return ph, T_B_P, scene, None
    from echogui.devices.sim.patient import realize

    patient = realize(opts.patient, opts.layout)
    scene = build_scene((patient.vertices, patient.faces), with_bed=True, with_board=True, board_T_B=board_T_B,
                        patient_T_B=patient.T_B_P, layout=opts.layout, bed=patient.mattress,
                        extra_meshes=patient.scene_meshes(opts.layout))
    scene.motion = patient.motion(scene.index("body"))
    return None, patient.T_B_P, scene, patient


def _patient_truth(truth: dict, patient) -> dict:
    """The truth of a widened patient: its PMI (by the rule, on the posed body) and its spec."""
    body = patient.body
    truth["phantom"] = body.name
    truth["pmi_P"] = patient.pmi_m
    truth["pmi_B"] = patient.pmi_B
    truth["pmi_normal_B"] = patient.T_B_P[:3, :3] @ patient.pmi_normal
    truth["is_template_source"] = bool(body.meta.get("is_template_source", False))
    truth.update(patient.truth())
    return truth


def true_board_T_B(opts: SimOptions) -> np.ndarray:
    tilt = Rotation.from_euler("xy", np.radians(opts.board_tilt_deg)).as_matrix()
    T = opts.layout.board_T_B @ make_T(tilt, np.zeros(3))
    T[:2, 3] += np.asarray(opts.board_shift_m, dtype=float)
    if opts.board_lean_deg:
        # Lean about the board's x axis with the low edge (-y) resting on the table top, the
        # board's centre where the layout puts it.
        T = T @ make_T(Rotation.from_euler("x", opts.board_lean_deg, degrees=True).as_matrix(), np.zeros(3))
    return T


# The clutter set-up's side table: its top this much larger than the board's footprint on
# each side (table top in the sector), 0.2 m clear of the floor's edge effects.
CLUTTER_TABLE_MARGIN_M = (0.10, 0.12)


def _clutter_meshes(opts: SimOptions, board: np.ndarray):
    """The leaning board, the table it rests on and the prop under its raised edge."""
    from echogui.devices.sim.scene import Mesh, box_mesh

    lay = opts.layout
    bx, by = lay.board_size_m
    th = lay.board_thickness_m
    corners = np.array([[sx * bx / 2, sy * by / 2, z] for sx in (-1, 1) for sy in (-1, 1) for z in (0.0, -th)])
    c_B = transform_points(board, corners)
    top = float(c_B[:, 2].min())  # the board's low edge rests on the table top
    lo = c_B[:, :2].min(axis=0) - CLUTTER_TABLE_MARGIN_M
    hi = c_B[:, :2].max(axis=0) + CLUTTER_TABLE_MARGIN_M
    v, f = box_mesh([lo[0], lo[1], lay.floor_z_m + 0.001], [hi[0], hi[1], top])
    meshes = [Mesh("table", v, f)]
    # The prop: a block under the raised edge, set back so that the board hides it from above.
    raised = c_B[(corners[:, 1] > 0) & (corners[:, 2] < 0)]
    y_prop = float(raised[:, 1].mean()) - 0.06
    z_prop = float(np.interp(y_prop, [c_B[:, 1].min(), raised[:, 1].mean()], [top, raised[:, 2].mean()])) - 0.002
    v, f = box_mesh([lo[0] + 0.15, y_prop - 0.02, top], [hi[0] - 0.15, y_prop + 0.02, z_prop])
    meshes.append(Mesh("prop", v, f))
    v, f = box_mesh([-bx / 2, -by / 2, -th], [bx / 2, by / 2, 0.0])
    meshes.append(Mesh("board", transform_points(board, v), f))
    return meshes


def calibration_scene(opts: SimOptions, board: np.ndarray):
    """(phantom or None, T_B_P, scene, realised patient or None) of a calibration capture: the
    work cell with its board (`_scene`), and for `board_lean_deg` > 0 the clutter set-up's
    table, prop and leaning board in place of the board."""
    from echogui.devices.sim.scene import Scene

    ph, T_B_P, scene, patient = _scene(opts, board)
    if not opts.board_lean_deg:
        return ph, T_B_P, scene, patient
    motion = scene.motion
    scene = Scene([m for m in scene.meshes if m.name != "board"] + _clutter_meshes(opts, board))
    if patient is not None:
        scene.motion = patient.motion(scene.index("body"))
    else:
        scene.motion = motion
    return ph, T_B_P, scene, patient


def taught_calibration_poses(scene, board_T_B: np.ndarray, T_C_L: np.ndarray, n: int = 20, seed: int = 0,
                             height_m=(0.25, 0.60), tilt_deg: float = 25.0, yaw_deg: float = 45.0,
                             min_board_fraction: float = 0.60, sector_deg=SECTOR_DEG,
                             board_size_m=(0.6, 0.9)) -> np.ndarray:
    """`n` TCP poses as an operator teaches them over the board, without a planner: the LiDAR
    `height_m` above the board, the tool's roll and pitch within +-`tilt_deg` of looking
    straight at the board and its yaw within +-`yaw_deg` of the board's long axis, aimed at a
    random point of the board's central area, each re-drawn until at least
    `min_board_fraction` of the sector's rays (noise-free) hit the board."""
    rng = np.random.default_rng([seed, 3])
    board_i = scene.index("board")
    n_B = board_T_B[:3, 2]
    bx, by = board_T_B[:3, 0], board_T_B[:3, 1]
    # Tool looking down the board normal (z_C = -n_B), the scan plane (normal y_C) along the
    # board's long side at zero yaw.
    R0 = np.stack([by, bx, -n_B], axis=1)
    ang = np.radians(np.arange(sector_deg[0], sector_deg[1] + 1e-9, 1.0))
    d_L = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    poses = []
    for _ in range(200 * n):
        R = Rotation.from_rotvec(np.radians(rng.uniform(-yaw_deg, yaw_deg)) * n_B).as_matrix() @ R0
        R = R @ Rotation.from_euler("xy", rng.uniform(-tilt_deg, tilt_deg, 2), degrees=True).as_matrix()
        target = board_T_B[:3, 3] + bx * rng.uniform(-0.3, 0.3) * board_size_m[0] \
            + by * rng.uniform(-0.3, 0.3) * board_size_m[1]
        R_B_L = R @ T_C_L[:3, :3]
        view = -R_B_L[:, 0]  # the sector's centre ray
        h = rng.uniform(*height_m)
        cos_v = -(view @ n_B)
        if cos_v < 0.5:
            continue
        o = target - view * (h / cos_v)
        T_B_C = make_T(R, o - R @ T_C_L[:3, 3])
        hits = scene.cast(np.broadcast_to(o, d_L.shape), d_L @ R_B_L.T)
        if np.mean(hits.geometry == board_i) >= min_board_fraction:
            poses.append(T_B_C)
            if len(poses) == n:
                return np.stack(poses)
    raise ValueError(f"only {len(poses)} of {n} taught poses see the board with "
                     f"{100 * min_board_fraction:.0f} % of the sector")


def _truth_common(opts: SimOptions, kind: str, ph, T_B_P, board_T_B) -> dict:
    n = board_T_B[:3, 2]
    truth = {
        "kind": kind, "seed": opts.seed, "phantom": getattr(ph, "name", None),
        "T_C_L": opts.T_C_L_true, "T_C_L_nominal": planning.NOMINAL_T_C_L, "T_F_C": mount.T_F_C,
        "rotvec_rad": Rotation.from_matrix(opts.T_C_L_true[:3, :3]).as_rotvec(),
        "translation_m": opts.T_C_L_true[:3, 3],
        "patient_T_B": T_B_P, "patient_shift_m": list(opts.patient_shift_m),
        "patient_yaw_deg": opts.patient_yaw_deg,
        "board_T_B": board_T_B, "board_plane_B": {"normal": n, "offset_m": float(-n @ board_T_B[:3, 3])},
        "lidar_latency_s": opts.lidar_latency_s, "robot_noise_m": opts.robot_noise_m,
        "sensor_model": opts.model.to_json(), "layout": opts.layout.to_json(),
    }
    meta = getattr(ph, "meta", {}) if ph is not None else {}
    pmi = getattr(ph, "pmi_m", meta.get("pmi_m"))
    if pmi is not None:
        normal = getattr(ph, "pmi_normal", meta.get("pmi_normal"))
        truth["pmi_P"] = np.asarray(pmi, dtype=float)
        truth["pmi_B"] = transform_points(T_B_P, np.asarray(pmi, dtype=float)[None])[0]
        truth["pmi_normal_B"] = T_B_P[:3, :3] @ np.asarray(normal, dtype=float)
        truth["is_template_source"] = bool(getattr(ph, "is_template_source", meta.get("is_template_source", False)))
    return truth


def _reported(T: np.ndarray, opts: SimOptions, rng) -> np.ndarray:
    if opts.robot_noise_m <= 0:
        return T.copy()
    out = T.copy()
    out[..., :3, 3] += rng.normal(0.0, opts.robot_noise_m, out[..., :3, 3].shape)
    return out


def simulate_calibration(opts: SimOptions = SimOptions()) -> tuple[dict, dict]:
    """-> (contract calibration capture arrays, truth dict)."""
    board = true_board_T_B(opts)
    ph, T_B_P, scene, patient = calibration_scene(opts, board)
    if opts.pose_design == "taught":
        poses = taught_calibration_poses(scene, board, opts.T_C_L_true, n=opts.n_poses, seed=opts.seed,
                                         board_size_m=opts.layout.board_size_m)
    elif opts.pose_design == "planned":
        poses = calibration_planning.calibration_poses(opts.layout.board_T_B, n=opts.n_poses,
                                                       standoff_m=opts.standoff_m, seed=opts.seed,
                                                       board_size_m=opts.layout.board_size_m)
    else:
        raise ValueError(f"unknown pose design {opts.pose_design!r}")
    record_s = opts.revolutions / opts.model.rotation_hz
    steps = []
    for k, T in enumerate(poses):
        if k:
            steps.append(("move", T, opts.move_speed_m_s, opts.move_acc_m_s2, f"move{k}"))
        steps += [("dwell", opts.settle_s, f"settle{k}"), ("dwell", record_s, k)]
    traj = plan_trajectory(poses[0], steps, t0=T_START_S)
    sensor = C1Sensor(scene, opts.model, seed=opts.seed, t_origin=T_START_S)
    rng = np.random.default_rng([opts.seed, 1])
    idx, ang, rr, qq, labels = [], [], [], [], []
    for k, T in enumerate(poses):
        t0, t1, _ = traj.segment(k)
        T_B_L = T @ opts.T_C_L_true  # the robot holds still while recording
        t, a, r, q, _, lab = sensor.scan_with_truth(
            t0, t1, lambda t, T_B_L=T_B_L: np.broadcast_to(T_B_L, (len(t), 4, 4)))
        idx.append(np.full(len(t), k, np.int32))
        ang.append(a)
        rr.append(r)
        qq.append(q)
        labels.append(lab)
    arrays = {"tcp_poses": _reported(poses, opts, rng), "pose_index": np.concatenate(idx),
              "angle_deg": np.concatenate(ang), "range_m": np.concatenate(rr),
              "quality": np.concatenate(qq).astype(np.uint8)}
    truth = _truth_common(opts, "calibration", ph, T_B_P, board)
    if patient is not None:
        truth = _patient_truth(truth, patient)
    truth["tcp_poses_true"] = poses
    truth["board_lean_deg"] = opts.board_lean_deg
    truth["pose_design"] = opts.pose_design
    # Per sample (in memory only, like surface_points_B): what each return hit. "on_board":
    # the board's front face (not its edges' faces, whose returns are off the board plane).
    geometry = np.concatenate([lab["geometry"] for lab in labels])
    hit = np.concatenate([lab["hit_B"] for lab in labels])
    n = board[:3, 2]
    with np.errstate(invalid="ignore"):
        on_face = np.abs((hit - board[:3, 3]) @ n) < 1e-4
    truth["sample_truth"] = {"geometry_names": list(scene.names), "geometry": geometry,
                             "on_board": (geometry == scene.index("board")) & on_face,
                             "mixed": np.concatenate([lab["mixed"] for lab in labels]),
                             "outlier": np.concatenate([lab["outlier"] for lab in labels])}
    return arrays, truth


def simulate_sweeps(opts: SimOptions = SimOptions()) -> tuple[SweepCapture, dict]:
    """-> (sweep capture, truth dict). The truth dict carries the noise-free
    front-surface points under the key `surface_points_B` (not written to JSON)."""
    board = true_board_T_B(opts)
    ph, T_B_P, scene, patient = _scene(opts, board)
    if opts.paths is not None:
        paths = list(opts.paths)
    elif opts.sweep is None:
        paths = planning.sweep_paths(planning.chest_region(opts.layout), planning.NOMINAL_T_C_L,
                                     clearance_m=opts.clearance_m, tilts_deg=opts.tilts_deg,
                                     lateral_offsets_m=opts.lateral_offsets_m, speed_m_s=opts.speed_m_s)
    else:
        from echogui.devices.sim.sweep_aim import sweep_paths_for

        if opts.sweep.aim == "patient" and patient is None:
            raise ValueError("sweeps aimed at the patient need a patient spec")
        paths = sweep_paths_for(opts.sweep, opts.layout, None if patient is None else patient.landmarks_m, T_B_P)
    steps = []
    for i, p in enumerate(paths):
        if i:
            steps.append(("move", p.T_start, opts.move_speed_m_s, opts.move_acc_m_s2, f"transfer{i}"))
            steps.append(("dwell", opts.settle_s, f"settle{i}"))
        steps.append(("move", p.T_end, p.speed_m_s, opts.sweep_acc_m_s2, i))
        steps.append(("dwell", 0.1, f"end{i}"))
    traj = plan_trajectory(paths[0].T_start, [("dwell", 0.1, "lead-in")] + steps, t0=T_START_S)
    sensor = C1Sensor(scene, opts.model, seed=opts.seed, t_origin=T_START_S)
    rng = np.random.default_rng([opts.seed, 1])

    def lidar_pose(t):
        return traj.pose_at(t) @ opts.T_C_L_true

    ts, ang, rr, qq, si = [], [], [], [], []
    for i in range(len(paths)):
        t0, t1, _ = traj.segment(i)
        t, a, r, q, _ = sensor.scan(t0, t1, lidar_pose)
        ts.append(t + opts.lidar_latency_s)
        ang.append(a)
        rr.append(r)
        qq.append(q)
        si.append(np.full(len(t), i, np.int8))
    w0 = traj.segment(0)[0]
    w1 = traj.segment(len(paths) - 1)[1]
    rt, rT = traj.window(w0 - 0.05, w1 + 0.05 + max(opts.lidar_latency_s, 0.0))
    arrays = SweepCapture(robot_t=rt.copy(), robot_tcp_poses=_reported(rT, opts, rng),
                          lidar_t=np.concatenate(ts), angle_deg=np.concatenate(ang),
                          range_m=np.concatenate(rr), quality=np.concatenate(qq).astype(np.uint8),
                          sweep_index=np.concatenate(si))
    truth = _truth_common(opts, "sweeps", ph, T_B_P, board)
    if patient is not None:
        truth = _patient_truth(truth, patient)
    if opts.sweep is not None:
        truth["sweep_spec"] = opts.sweep.to_json()
    truth["sweep_paths"] = [{"T_start": p.T_start, "T_end": p.T_end, "speed_m_s": p.speed_m_s,
                             "tilt_deg": p.tilt_deg, "lateral_offset_m": p.lateral_offset_m} for p in paths]
    truth["sweep_windows_s"] = [list(traj.segment(i)[:2]) for i in range(len(paths))]
    if ph is not None or patient is not None:
        truth["surface_points_B"] = front_surface_points(scene, opts.layout, T_B_P, seed=opts.seed)
    return arrays, truth


def front_surface_points(scene, layout: planning.WorkcellLayout, T_B_P: np.ndarray,
                         spacing_m: float = 0.003, seed: int = 0) -> np.ndarray:
    """Noise-free body points that a LiDAR above the chest can see: a jittered grid of rays
    along -anterior over the chest region +-15 cm, keeping first hits on the body, plus rays
    from 30 deg either side about the head axis for the flanks that the tilted sweeps see."""
    rng = np.random.default_rng([seed, 2])
    body = scene.index("body")
    y0, y1 = layout.chest_y_range_m
    xs = np.arange(-0.30, 0.30, spacing_m)
    ys = np.arange(y0 - 0.15, y1 + 0.15, spacing_m)
    X, Y = np.meshgrid(xs, ys)
    pts = []
    for tilt in (0.0, 30.0, -30.0):
        g = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 0.0)], axis=1)
        g[:, :2] += rng.uniform(-0.5, 0.5, (len(g), 2)) * spacing_m
        d = Rotation.from_euler("y", np.radians(tilt)).apply([0.0, 0.0, -1.0])
        o_P = g - d * 1.5  # start 1.5 m back along the ray, above everything
        o_B = transform_points(T_B_P, o_P)
        d_B = np.broadcast_to(T_B_P[:3, :3] @ d, o_B.shape)
        h = scene.cast(o_B, d_B)
        keep = h.geometry == body
        pts.append(o_B[keep] + d_B[keep] * h.distance_m[keep, None])
    return np.concatenate(pts)


# ---------------------------------------------------------------------------------------
# writing


def save_npz_deterministic(path: str | Path, arrays: dict) -> None:
    """Same arrays, same bytes (core.io.save_npz_atomic writes fixed zip dates)."""
    save_npz_atomic(path, **arrays)


def truth_paths(capture_path: str | Path) -> tuple[Path, Path]:
    """CAPTURE.npz -> (CAPTURE.truth.json, CAPTURE.truth.ply)."""
    p = Path(capture_path)
    stem = p.name[:-4] if p.name.endswith(".npz") else p.name
    return p.with_name(stem + ".truth.json"), p.with_name(stem + ".truth.ply")


def write_capture(path: str | Path, arrays: dict, truth: dict) -> dict:
    """Write the capture, its truth JSON and (when present) the truth surface PLY."""
    path = Path(path)
    json_path, ply_path = truth_paths(path)
    truth = dict(truth)
    truth.pop("sample_truth", None)  # per-sample labels: for benchmarks in memory, not a file
    surface = truth.pop("surface_points_B", None)
    if surface is not None and len(surface):
        write_cloud_ply(ply_path, surface)
        truth["surface_truth_ply"] = ply_path.name
    truth["capture"] = path.name
    save_npz_deterministic(path, arrays)
    write_json_atomic(json_path, truth)
    return truth
