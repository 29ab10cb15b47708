"""A widened simulated patient: a body, how it lies, its build and its breathing, from a spec.

`PatientSpec` (frozen, JSON round-trip) names a body - a shipped phantom or a population body
(devices/sim/population.py) - and every run-time variation: the posture (posture.py), the
placement on the bed (shift, yaw, how far it sinks into the soft mattress), smooth random
deformations of its build (Gaussian bumps along the skin normal) and its breathing
(breathing.py). `realize` turns a spec into meshes, the ground truth and the breathing hook.
Drawing specs from a family and a seed is trials.py.

The ground-truth PMI is recomputed by the contract's rule ("The target") on the deformed,
posed, placed body: x midway between the (deformed) joint-l-clavicle and joint-l-shoulder,
y of vertex 1893, the first skin hit of a ray along -anterior. A hit on an arm makes the spec
invalid (PatientError), as does a PMI outside 8-11.5 cm from the midline, a normal with
z <= 0.5, or a point off the skin: `realize` never returns a patient whose truth is doubtful.
With breathing the PMI is the one of the mean (static) surface; its rise amplitude is recorded.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from echogui.core import planning
from echogui.core.geometry import invert_T, transform_points
from echogui.devices.sim import bedding
from echogui.devices.sim.breathing import Breathing, BreathingMotion, breathing_weights
from echogui.devices.sim.population import BodyModel, Rig, load_body, load_rig
from echogui.devices.sim.posture import PoseError, Posture, pose_body
from echogui.devices.sim.scene import Mesh, patient_placement

XIPHISTERNAL_VERTEX = 1893
JUGULAR_NOTCH_VERTEX = 1526
PMI_LATERAL_RANGE_M = (0.08, 0.115)
PMI_MIN_NORMAL_Z = 0.5
ARM_HIT_WEIGHT = 0.5
LEFT_ARM_MATTRESS_MARGIN_M = 0.01   # the robot-side arm stays this far inside the mattress edge
HEAD_CLEARANCE_TO_BED_END_M = 0.02  # a shift along the bed keeps the crown on the mattress
PILLOW_SINK_M = 0.01                # the head sinks this far into the pillow
MIN_PILLOW_TOP_M = 0.02


class PatientError(ValueError):
    """The spec cannot be realised with a trustworthy ground truth (redraw it)."""


@dataclass(frozen=True)
class Placement:
    shift_m: tuple = (0.0, 0.0)   # off the bed marks: across (+x_B, towards the robot), along (+y_B, headward)
    yaw_deg: float = 0.0          # about the mattress normal, about the chest centre
    sink_m: float = 0.0           # into the soft mattress (0-0.03)

    def __post_init__(self):
        object.__setattr__(self, "shift_m", tuple(float(x) for x in self.shift_m))
        if len(self.shift_m) != 2:
            raise ValueError("placement shift_m needs two values (across, along)")
        if not (abs(self.shift_m[0]) <= 0.15 and abs(self.shift_m[1]) <= 0.30):
            raise ValueError(f"placement shift_m must be within +-0.15 (across) and +-0.30 (along), got {self.shift_m}")
        if not abs(self.yaw_deg) <= 30.0:
            raise ValueError(f"placement yaw_deg must be within +-30, got {self.yaw_deg}")
        if not 0.0 <= self.sink_m <= 0.05:
            raise ValueError(f"placement sink_m must be in 0..0.05, got {self.sink_m}")


@dataclass(frozen=True)
class Build:
    """Smooth deformations: Gaussian bumps along the skin normal at hm08 vertices."""

    bumps: tuple = ()             # ((vertex index, sigma_m, amplitude_m), ...); amplitude signed

    def __post_init__(self):
        b = tuple((int(i), float(s), float(a)) for i, s, a in self.bumps)
        for i, s, a in b:
            if not (0 <= i and 0.01 <= s <= 0.3 and abs(a) <= 0.05):
                raise ValueError(f"build bump ({i}, {s}, {a}) out of range (sigma 0.01-0.3 m, |amplitude| <= 0.05 m)")
        object.__setattr__(self, "bumps", b)


@dataclass(frozen=True)
class PatientSpec:
    body: str
    posture: Posture = field(default_factory=Posture)
    placement: Placement = field(default_factory=Placement)
    build: Build = field(default_factory=Build)
    breathing: Breathing = field(default_factory=Breathing)
    origin: str = ""              # where the draw came from, e.g. "tune:3:5" or "seed:42" (a label)

    def to_json(self) -> dict:
        d = asdict(self)
        d["build"]["bumps"] = [list(b) for b in self.build.bumps]
        return d

    @classmethod
    def from_json(cls, d: dict) -> "PatientSpec":
        if not isinstance(d, dict) or "body" not in d:
            raise ValueError("a patient spec is a JSON object with at least 'body'")
        known = {"body", "posture", "placement", "build", "breathing", "origin"}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown patient spec keys: {', '.join(sorted(unknown))}")
        try:
            return cls(body=str(d["body"]), posture=Posture.from_json(d.get("posture", {})),
                       placement=Placement(**d.get("placement", {})),
                       build=Build(bumps=tuple(tuple(b) for b in d.get("build", {}).get("bumps", ()))),
                       breathing=Breathing(**d.get("breathing", {})), origin=str(d.get("origin", "")))
        except TypeError as exc:  # an unknown or missing field inside a part
            raise ValueError(f"bad patient spec: {exc}") from None

    def with_(self, **changes) -> "PatientSpec":
        return replace(self, **changes)


@dataclass
class Patient:
    """A realised spec: meshes and ground truth. Body, pillow in {P}; bedding in the bed frame."""

    spec: PatientSpec
    body: BodyModel
    vertices: np.ndarray          # (V, 3) {P}: deformed, posed, sunk
    faces: np.ndarray
    joints: dict
    T_B_P: np.ndarray             # {P} in {B} (the placement's shift and yaw)
    pmi_m: np.ndarray             # {P}
    pmi_normal: np.ndarray        # {P}
    landmarks_m: dict
    posture_applied: dict
    breathing_w: np.ndarray       # (V,) breathing weight per vertex
    pmi_breathing_amplitude_m: float   # peak-to-peak rise at the PMI
    extra_meshes_P: list = field(default_factory=list)   # [(name, v, f)] in {P} (pillow)
    bed_meshes: list = field(default_factory=list)       # [(name, v, f)] in the bed frame
    mattress: tuple | None = None  # (v, f) bed frame: the soft mattress replacing bed.ply

    @property
    def pmi_B(self) -> np.ndarray:
        return transform_points(self.T_B_P, self.pmi_m[None])[0]

    def scene_meshes(self, layout: planning.WorkcellLayout) -> list[Mesh]:
        """Pillow and arm boards in {B}; the body and the bed are placed by scene.build_scene."""
        out = [Mesh(n, transform_points(self.T_B_P, v), f) for n, v, f in self.extra_meshes_P]
        out += [Mesh(n, transform_points(layout.T_B_bed, v), f) for n, v, f in self.bed_meshes]
        return out

    def motion(self, body_geometry: int) -> BreathingMotion | None:
        if self.spec.breathing.amplitude_m == 0.0:
            return None
        return BreathingMotion(self.spec.breathing, self.breathing_w, self.faces, body_geometry,
                               self.T_B_P[:3, 2])

    def truth(self) -> dict:
        """What a capture's truth JSON records about the patient."""
        lat = self.pmi_construction["lateral_offset_m"]
        return {"patient_spec": self.spec.to_json(), "body": self.body.name, "body_source": self.body.source,
                "body_family": self.body.family, "sex": self.body.sex, "posture_family": self.spec.posture.family,
                "posture_applied": self.posture_applied, "breathing": self.spec.breathing.to_json(),
                "pmi_breathing_amplitude_m": self.pmi_breathing_amplitude_m,
                "pmi_construction": self.pmi_construction, "pmi_lateral_offset_m": lat,
                "landmarks_P": self.landmarks_m}

    pmi_construction: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (the rule tools/phantoms/anatomy.py uses)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0)


def deformation(v_rest: np.ndarray, normals: np.ndarray, build: Build, points: np.ndarray) -> np.ndarray:
    """The build's displacement field at `points` (N, 3): sum of a_k n_k exp(-|x-c_k|^2 / 2 s_k^2)."""
    d = np.zeros_like(points)
    for i, s, a in build.bumps:
        c, n = v_rest[i], normals[i]
        g = np.exp(-np.sum((points - c) ** 2, axis=1) / (2.0 * s * s))
        d += (a * g)[:, None] * n
    return d


def pmi_by_rule(v: np.ndarray, f: np.ndarray, joints: dict, arm_weight: np.ndarray) -> tuple:
    """(pmi, normal, construction) by the contract's rule; raises PatientError when the ray
    hits an arm or misses."""
    import open3d as o3d

    x = 0.5 * (joints["joint-l-clavicle"][0] + joints["joint-l-shoulder"][0])
    y = v[XIPHISTERNAL_VERTEX, 1]
    top = v[:, 2].max() + 1.0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    ans = scene.cast_rays(o3d.core.Tensor(np.array([[x, y, top, 0.0, 0.0, -1.0]], np.float32)))
    t = float(ans["t_hit"].numpy()[0])
    if not np.isfinite(t):
        raise PatientError("the PMI ray misses the body")
    fid = int(ans["primitive_ids"].numpy()[0])
    uv = ans["primitive_uvs"].numpy()[0].astype(np.float64)
    w = np.array([1.0 - uv[0] - uv[1], uv[0], uv[1]])
    tri = f[fid]
    pmi = w @ v[tri]
    normals = vertex_normals(v, f)
    n = w @ normals[tri]
    n /= np.linalg.norm(n)
    arm_hit = float(arm_weight[tri].max())
    midline_x = 0.5 * (v[JUGULAR_NOTCH_VERTEX, 0] + v[XIPHISTERNAL_VERTEX, 0])
    construction = {
        "rule": "x midway between joint-l-clavicle and joint-l-shoulder centroids (deformed, posed); "
                "y of hm08 vertex 1893; first skin hit of a ray along -z (-anterior)",
        "ray_x_m": float(x), "ray_y_m": float(y), "midline_x_m": float(midline_x),
        "lateral_offset_m": float(pmi[0] - midline_x), "hit_face_arm_weight": arm_hit,
        "skin_distance_m": float(scene.compute_distance(o3d.core.Tensor(pmi[None].astype(np.float32))).numpy()[0]),
    }
    if arm_hit > ARM_HIT_WEIGHT:
        raise PatientError("an arm covers the PMI (the rule's ray hits the arm, not the chest)")
    construction["_tri"], construction["_bary"] = tri, w   # for fields on the mesh (popped by realize)
    return pmi, n, construction


def check_truth(pmi_normal: np.ndarray, c: dict) -> list[str]:
    lo, hi = PMI_LATERAL_RANGE_M
    problems = []
    if not lo <= c["lateral_offset_m"] <= hi:
        problems.append(f"PMI {c['lateral_offset_m'] * 100:.1f} cm left of the midline, outside {lo * 100:.0f}-{hi * 100:.1f} cm")
    if pmi_normal[2] <= PMI_MIN_NORMAL_Z:
        problems.append(f"PMI normal z {pmi_normal[2]:.2f} <= {PMI_MIN_NORMAL_Z}")
    if c["skin_distance_m"] > 1e-3:
        problems.append(f"PMI {c['skin_distance_m'] * 1e3:.2f} mm off the skin")
    return problems


def placement_T_B_P(body: BodyModel, placement: Placement, layout: planning.WorkcellLayout) -> tuple[np.ndarray, tuple]:
    """(T_B_P, the shift applied): the along-bed shift is limited so the crown stays on the
    mattress (the shipped bodies lie with the crown 8 cm from its head end)."""
    dx, dy = placement.shift_m
    crown = float(body.vertices[:, 1].max())
    dy = min(dy, layout.bed_size_m[1] / 2 - HEAD_CLEARANCE_TO_BED_END_M - crown)
    return patient_placement(layout, (dx, dy), placement.yaw_deg), (float(dx), float(dy))


def realize(spec: PatientSpec, layout: planning.WorkcellLayout = planning.DEFAULT_LAYOUT,
            rig: Rig | None = None) -> Patient:
    """Meshes and ground truth of a spec. Raises PatientError (or PoseError, a ValueError) when
    the spec cannot give a trustworthy ground truth, InputError for an unknown body."""
    rig = rig or load_rig()
    body = load_body(spec.body)
    v0, f = body.vertices, body.faces
    n0 = vertex_normals(v0, f)
    # build: the field moves the skin and the joints inside it alike
    v = v0 + deformation(v0, n0, spec.build, v0)
    names = sorted(body.joints)
    jp = np.array([body.joints[k] for k in names])
    joints = dict(zip(names, jp + deformation(v0, n0, spec.build, jp)))
    T_B_P, shift_applied = placement_T_B_P(body, spec.placement, layout)
    T_bed_P = invert_T(layout.T_B_bed) @ T_B_P
    half_w = layout.bed_size_m[0] / 2

    def fits(side: str, p: np.ndarray) -> bool:
        # The robot stands by the patient's left: that arm stays on the mattress (no board there).
        if side != "l":
            return True
        return bool(transform_points(T_bed_P, p)[:, 0].max() <= half_w - LEFT_ARM_MATTRESS_MARGIN_M)

    x_rule = 0.5 * (joints["joint-l-clavicle"][0] + joints["joint-l-shoulder"][0])
    pmi_xy = np.array([x_rule, v[XIPHISTERNAL_VERTEX, 1]])
    try:
        posed = pose_body(v, f, joints, rig, spec.posture, pmi_xy, float(v[XIPHISTERNAL_VERTEX, 1]), fits)
    except PoseError as exc:
        raise PatientError(str(exc)) from None
    v = posed.vertices
    v[:, 2] = np.maximum(v[:, 2], 0.0)     # the mattress flattens what the bumps pushed into it
    sink = spec.placement.sink_m
    v[:, 2] -= sink
    joints = {k: p - [0.0, 0.0, sink] for k, p in posed.joints.items()}
    pmi, normal, construction = pmi_by_rule(v, f, joints, rig.arms)
    problems = check_truth(normal, construction)
    if problems:
        raise PatientError("; ".join(problems))

    still = np.clip(rig.arms + rig.weights["shoulder_l"] + rig.weights["shoulder_r"] + rig.neck_head, 0.0, 1.0)
    levels = {"xiphoid": v[XIPHISTERNAL_VERTEX, 1],
              "clavicle": 0.5 * (joints["joint-l-clavicle"][1] + joints["joint-r-clavicle"][1]),
              "pelvis": joints["joint-pelvis"][1]}
    w_breath = breathing_weights(v + [0.0, 0.0, sink], still, levels, spec.breathing.abdominal_share)
    w_pmi = float(construction.pop("_bary") @ w_breath[construction.pop("_tri")])

    # pillow under the head, resting on the (sunk) mattress
    head_low = posed.head_lowest_z_m - sink
    pillow_top = max(head_low + PILLOW_SINK_M, MIN_PILLOW_TOP_M - sink)
    y_neck = joints["joint-neck"][1]
    centre = (float(0.5 * (joints["joint-l-clavicle"][0] + joints["joint-r-clavicle"][0])),
              float(y_neck + bedding.PILLOW_HALF_SIZE_M[1] - 0.02))
    pv, pf = bedding.pillow_mesh(centre, pillow_top + sink)
    pv[:, 2] -= sink
    extra = [("pillow", pv, pf)]

    bed_meshes = []
    v_bed = transform_points(T_bed_P, v)
    for side in ("l", "r"):
        arm = rig.arm(side) > 0.5
        board = bedding.arm_board(v_bed[arm, :2], -sink)
        if board is not None:
            bed_meshes.append((f"arm_board_{side}", *board))
    mattress = None
    if sink > 0:
        contact = v_bed[v[:, 2] <= -sink + bedding.CONTACT_HEIGHT_M, :2]
        pill_bed = transform_points(T_bed_P, pv)
        contact = np.concatenate([contact, pill_bed[pv[:, 2] <= -sink + 0.5 * (pillow_top + sink), :2]])
        mattress = bedding.soft_mattress(contact, sink)

    lm = {
        "sternoclavicular_joint_left": joints["joint-l-clavicle"], "sternoclavicular_joint_right": joints["joint-r-clavicle"],
        "shoulder_joint_left": joints["joint-l-shoulder"], "shoulder_joint_right": joints["joint-r-shoulder"],
        "jugular_notch": v[JUGULAR_NOTCH_VERTEX], "xiphisternal_junction": v[XIPHISTERNAL_VERTEX],
        "elbow_left": joints["joint-l-elbow"], "elbow_right": joints["joint-r-elbow"],
        "hand_left": joints["joint-l-hand"], "hand_right": joints["joint-r-hand"],
    }
    applied = dict(posed.applied, pillow_top_m=float(pillow_top), shift_applied_m=list(shift_applied))
    return Patient(spec=spec, body=body, vertices=v, faces=f, joints=joints, T_B_P=T_B_P, pmi_m=pmi,
                   pmi_normal=normal, landmarks_m=lm, posture_applied=applied, breathing_w=w_breath,
                   pmi_breathing_amplitude_m=spec.breathing.amplitude_m * w_pmi, extra_meshes_P=extra,
                   bed_meshes=bed_meshes, mattress=mattress, pmi_construction=construction)
