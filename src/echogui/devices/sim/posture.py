"""Re-posing a lowered body: each arm from along the side to abducted, the elbow flexed, the hand
on the bed or resting on the abdomen, and the neck flexed onto a pillow.

Linear-blend skinning with MakeHuman's default-rig weights (devices/sim/population.Rig), the
same weights tools/phantoms/body.py lowers the arms with: the upper arm turns about the
shoulder joint, the forearm and hand about the (moved) elbow, `shoulder01` half as far as the
upper arm (it smooths the armpit); the neck's three bones and the head each turn a quarter of
the neck flexion about their own head joints. Skinning weights do not depend on the pose, so
the shipped lowered pose is the rest pose here.

A hand on the bed keeps the arm's contact with the mattress: abduction and elbow flexion turn
the segments about vertical axes (through the shoulder, then the elbow), which leaves every
arm vertex at its height. A hand on the abdomen lifts the elbow a little and lays the forearm
on the abdomen: its direction points at a wrist target below the xiphoid, and it is lowered
until it rests on the skin (within 5 mm, never inside the rest of the body - which includes an
arm already lying there - by a ray-parity test), the wrist on the abdomen, rising at most 32
deg from the elbow; the forearm turns about its axis so the palm faces down and the wrist bends
so the hand lies on the skin. Every pose keeps the arm
ARM_CLEARANCE_M from the torso where it is not meant to touch (body.py's rule) and a forearm
on the abdomen off the PMI region; a pose that cannot is reported, never silently drawn.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from echogui.devices.sim.population import Rig

ARM_CLEARANCE_M = 0.015      # body.py: smallest gap between an arm and the torso
ARMPIT_SKIP_M = 0.12         # near the shoulder the arm always touches the chest wall
FOREARM_REST_GAP_M = 0.005   # a forearm on the abdomen comes at least this close to the skin
FOREARM_REST_MARGIN_DEG = 0.3  # and is lifted this much above the tilt where it would enter it
MAX_FOREARM_RISE_DEG = 32.0  # from the elbow up onto the abdomen
MAX_WRIST_ABOVE_SKIN_M = 0.06  # the wrist rests on the abdomen, not in the air above it
MAX_ELBOW_LIFT_DEG = 42.0    # the lowered upper arm slopes ~28 deg down to the bed: up to ~14 deg above level (heavy bodies)
MAX_ELBOW_FLEXION_DEG = 140.0
PMI_KEEP_OUT_M = (0.07, 0.035)  # no forearm within this |x| of the PMI above (PMI y - this y)
HANDS = ("bed", "abdomen")
FOREARM_TURNS = ("head", "body")


class PoseError(ValueError):
    """The asked posture cannot be made on this body (the arm would go through the torso, or a
    forearm would cover the PMI)."""


@dataclass(frozen=True)
class ArmPose:
    """One arm. Angles in degrees; 0 everywhere is the shipped lowered pose."""

    abduction_deg: float = 0.0        # upper arm's angle in the bed plane from along the side
                                      # (the lowered pose's own angle is the floor) to 90 = out
    elbow_flexion_deg: float = 0.0    # hand on the bed: forearm turned about the elbow, 0-60
    forearm: str = "head"             # hand on the bed: it turns towards the head or the body
    hand: str = "bed"                 # 'bed' | 'abdomen'
    hand_target_m: tuple = (0.0, 0.10)  # abdomen: wrist (across the midline from the arm's own
                                      # side, below the xiphisternal level), metres

    def __post_init__(self):
        if self.hand not in HANDS:
            raise ValueError(f"hand must be one of {HANDS}, not {self.hand!r}")
        if self.forearm not in FOREARM_TURNS:
            raise ValueError(f"forearm must be one of {FOREARM_TURNS}, not {self.forearm!r}")
        if not 0.0 <= self.abduction_deg <= 95.0:
            raise ValueError(f"abduction_deg must be in 0..95, got {self.abduction_deg}")
        if not 0.0 <= self.elbow_flexion_deg <= 90.0:
            raise ValueError(f"elbow_flexion_deg must be in 0..90, got {self.elbow_flexion_deg}")
        object.__setattr__(self, "hand_target_m", tuple(float(x) for x in self.hand_target_m))


@dataclass(frozen=True)
class Posture:
    left: ArmPose = field(default_factory=ArmPose)
    right: ArmPose = field(default_factory=ArmPose)
    neck_flexion_deg: float = 0.0     # 0-20: the head tilts chin-to-chest onto the pillow
    family: str = "sides"             # the posture family the draw came from (a label)

    def __post_init__(self):
        if not 0.0 <= self.neck_flexion_deg <= 30.0:
            raise ValueError(f"neck_flexion_deg must be in 0..30, got {self.neck_flexion_deg}")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, d: dict) -> "Posture":
        return cls(left=ArmPose(**d.get("left", {})), right=ArmPose(**d.get("right", {})),
                   neck_flexion_deg=float(d.get("neck_flexion_deg", 0.0)), family=str(d.get("family", "sides")))


@dataclass
class PosedBody:
    vertices: np.ndarray              # (V, 3) {P}
    joints: dict[str, np.ndarray]
    applied: dict                     # per arm what was made (angles, limits), the neck, the pillow
    head_lowest_z_m: float            # lowest head point after the neck flexion (for the pillow)


def _rz(deg: float) -> Rotation:
    return Rotation.from_rotvec([0.0, 0.0, np.radians(deg)])


def _align(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The smallest rotation taking direction a onto direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        return Rotation.identity()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c))


def _lift(direction: np.ndarray, deg: float) -> Rotation:
    """Rotation turning `direction` towards +z (up) by deg, about a horizontal axis."""
    axis = np.cross(direction, [0.0, 0.0, 1.0])
    n = np.linalg.norm(axis)
    return Rotation.identity() if n < 1e-9 else Rotation.from_rotvec(axis / n * np.radians(deg))


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


class _Arm:
    """Linear-blend skinning of one arm about its lowered pose."""

    def __init__(self, rig: Rig, joints: dict, side: str):
        self.side = side
        self.sign = 1.0 if side == "l" else -1.0
        self.wu = rig.weights[f"upper_{side}"]
        self.wf = rig.weights[f"forearm_{side}"]
        self.wh = rig.weights[f"shoulder_{side}"]
        self.wk = rig.weights[f"hand_{side}"]          # the part of wf beyond the wrist
        self.idx = np.flatnonzero(self.wu + self.wf + self.wh > 1e-6)
        self.upper_idx = np.flatnonzero(self.wu > 0.5)
        self.fore_idx = np.flatnonzero(self.wf > 0.5)
        self.sh = joints[f"joint-{side}-shoulder"]
        self.el = joints[f"joint-{side}-elbow"]
        self.ha = joints[f"joint-{side}-hand"]

    @property
    def abduction0_deg(self) -> float:
        u = self.el - self.sh
        return float(np.degrees(np.arctan2(self.sign * u[0], -u[1])))

    def elbow(self, r_u: Rotation) -> np.ndarray:
        return self.sh + r_u.apply(self.el - self.sh)

    def apply(self, v: np.ndarray, r_u: Rotation, r_e: Rotation, idx: np.ndarray | None = None,
              r_w: Rotation | None = None) -> np.ndarray:
        """Posed positions of vertices idx (default: every vertex the arm moves) of v; r_e turns
        the forearm about the moved elbow after it has followed the upper arm, r_w (optional)
        then bends the hand about the moved wrist."""
        idx = self.idx if idx is None else idx
        # matrices rather than Rotation.apply: this runs thousands of times in a pose search
        Ru, Rf = r_u.as_matrix(), (r_e * r_u).as_matrix()
        Rh = Rotation.from_rotvec(0.5 * r_u.as_rotvec()).as_matrix()
        el_new = self.sh + Ru @ (self.el - self.sh)
        p = v[idx]
        wu, wf, wh = self.wu[idx, None], self.wf[idx, None], self.wh[idx, None]
        p_u = self.sh + (p - self.sh) @ Ru.T
        p_f = el_new + (p - self.el) @ Rf.T
        p_h = self.sh + (p - self.sh) @ Rh.T
        out = (1.0 - wu - wf - wh) * p + wu * p_u + wf * p_f + wh * p_h
        if r_w is not None:
            wk = self.wk[idx, None]
            wrist = el_new + Rf @ (self.ha - self.el)
            p_k = wrist + (p - self.ha) @ (r_w.as_matrix() @ Rf).T
            out += wk * (p_k - p_f)
        return out

    def joints_after(self, r_u: Rotation, r_e: Rotation) -> dict[str, np.ndarray]:
        el_new = self.elbow(r_u)
        return {f"joint-{self.side}-elbow": el_new,
                f"joint-{self.side}-hand": el_new + (r_e * r_u).apply(self.ha - self.el)}


class _Surface:
    """The rest of the body as seen from above (rays cast down), for laying a forearm on it."""

    def __init__(self, v: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
        self.top = float(v[:, 2].max()) + 0.5

    def height(self, xy: np.ndarray) -> np.ndarray:
        """Skin height under each (x, y), NaN where the ray misses the body."""
        rays = np.zeros((len(xy), 6), np.float32)
        rays[:, :2] = xy
        rays[:, 2] = self.top
        rays[:, 5] = -1.0
        t = self._scene.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        return np.where(np.isfinite(t), self.top - t, np.nan)

    def inside(self, p: np.ndarray) -> np.ndarray:
        """Points inside the body: an odd number of skin crossings straight up. (The arm's own
        faces are left out, so the mesh is open at that shoulder; rays up from the abdomen and
        the flank never pass there.) Unlike a height map, a point under a bulging flank is out."""
        rays = np.zeros((len(p), 6), np.float32)
        rays[:, :3] = p
        rays[:, 5] = 1.0
        n = self._scene.count_intersections(self._o3d.core.Tensor(rays)).numpy()
        return n % 2 == 1

    def distance(self, p: np.ndarray) -> np.ndarray:
        q = self._o3d.core.Tensor(np.asarray(p, np.float32))
        return self._scene.compute_distance(q).numpy().astype(np.float64)


def _torso_tree(v: np.ndarray, rig: Rig) -> cKDTree:
    torso = rig.arms + rig.weights["shoulder_l"] + rig.weights["shoulder_r"] < 0.02
    return cKDTree(v[torso])


def _clearance(arm: _Arm, posed: np.ndarray, tree: cKDTree, include_forearm: bool) -> float:
    far = arm.upper_idx[np.linalg.norm(posed[arm.upper_idx] - arm.sh, axis=1) > ARMPIT_SKIP_M]
    idx = np.concatenate([far, arm.fore_idx]) if include_forearm else far
    return float(tree.query(posed[idx])[0].min()) if len(idx) else np.inf


def _palm_down(arm: _Arm, v, r_u, f_dir, r_aim: Rotation) -> Rotation:
    """r_aim followed by the turn of the forearm about its own axis (pronation/supination,
    within +-90 deg) that faces the palm most nearly up or down: a hand laid on the abdomen
    lies flat on it. The palm's normal is the hand's least-spread direction."""
    hand = np.flatnonzero(arm.wk > 0.5)
    p = arm.apply(v, r_u, r_aim, hand)
    n = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)[2][2]
    k = f_dir / np.linalg.norm(f_dir)
    deg = np.arange(-90.0, 90.1, 5.0)
    th = np.radians(deg)
    # z of the normal turned by each angle about k (Rodrigues)
    nz = n[2] * np.cos(th) + np.cross(k, n)[2] * np.sin(th) + k[2] * (k @ n) * (1.0 - np.cos(th))
    best = float(deg[int(np.argmax(np.abs(nz)))])
    return Rotation.from_rotvec(k * np.radians(best)) * r_aim


def _bend_wrist(arm: _Arm, v, r_u, r_e, f_dir, rise_deg: float, surface: _Surface) -> Rotation:
    """The wrist flexion that lays the hand along the skin: the most downward bend between
    flat (hand horizontal) and none that keeps the hand out of the body."""
    hand = np.flatnonzero(arm.wk > 0.5)
    axis_dir = f_dir

    def bend(deg):
        return _lift(axis_dir, deg)

    def enters(deg):
        return bool(surface.inside(arm.apply(v, r_u, r_e, hand, r_w=bend(deg))).any())

    lo, hi = -max(rise_deg, 0.0) - 10.0, 0.0
    if enters(hi):
        return Rotation.identity()
    if not enters(lo):
        return bend(lo)
    for _ in range(10):
        mid = 0.5 * (lo + hi)
        if enters(mid):
            lo = mid
        else:
            hi = mid
    return bend(hi + FOREARM_REST_MARGIN_DEG)


def _covers_pmi(p: np.ndarray, pmi_xy: np.ndarray, slack_m: float = 0.0) -> bool:
    near = np.abs(p[:, 0] - pmi_xy[0]) < PMI_KEEP_OUT_M[0]
    return bool(np.any(p[near, 1] > pmi_xy[1] - PMI_KEEP_OUT_M[1] + slack_m))


def flex_neck(v: np.ndarray, joints: dict, rig: Rig, flexion_deg: float) -> tuple[np.ndarray, dict]:
    """The neck chain (neck01-03, head) turned chin-to-chest, a quarter of the flexion at each of
    joint-neck, the heads of neck02/neck03 and joint-head, about the body's left axis (+x)."""
    if flexion_deg == 0.0:
        return v, joints
    p0, p3 = joints["joint-neck"], joints["joint-head"]
    f2, f3 = rig.neck_chain_fractions
    pivots = [p0, p0 + f2 * (p3 - p0), p0 + f3 * (p3 - p0), p3]
    step = Rotation.from_rotvec([np.radians(flexion_deg) / 4.0, 0.0, 0.0])
    # The transform of bone k is the chain's: x -> R^(k+1) x + t_k, composed from the pivots.
    R = Rotation.identity()
    t = np.zeros(3)
    chain = []
    for p in pivots:
        # compose (current) o (rotate `step` about p): x -> R(step(x - p) + p) + t
        t = R.apply(p - step.apply(p)) + t
        R = R * step
        chain.append((R, t.copy()))
    bones = ("neck01", "neck02", "neck03", "head")
    w = np.stack([rig.weights[b] for b in bones])        # (4, V)
    moving = np.flatnonzero(w.sum(axis=0) > 1e-6)
    p = v[moving]
    out = v.copy()
    wsum = w[:, moving].sum(axis=0)[:, None]
    acc = (1.0 - wsum) * p
    for k, (Rk, tk) in enumerate(chain):
        acc += w[k, moving, None] * (Rk.apply(p) + tk)
    out[moving] = acc
    joints = dict(joints)
    Rh, th = chain[-1]
    joints["joint-head"] = Rh.apply(p3) + th
    return out, joints


def _pose_bed_arm(v, arm: _Arm, pose: ArmPose, tree: cKDTree, fits) -> tuple[np.ndarray, dict, dict]:
    """Abduction about the vertical through the shoulder, flexion about the vertical through
    the elbow; the asked angles are reduced (flexion first) until the arm clears the torso by
    ARM_CLEARANCE_M and `fits` (the bed's limit for this arm) accepts it."""
    a0 = arm.abduction0_deg
    a_asked = max(pose.abduction_deg, a0)
    turn = 1.0 if pose.forearm == "head" else -1.0
    limited = []
    for a in np.arange(a_asked, a0 - 1e-9, -2.0) if a_asked > a0 else [a0]:
        for flex in np.arange(pose.elbow_flexion_deg, -1e-9, -5.0) if pose.elbow_flexion_deg > 0 else [0.0]:
            r_u = _rz(arm.sign * (a - a0))
            r_e = _rz(arm.sign * turn * flex)
            posed = arm.apply(v, r_u, r_e)
            if not fits(posed):
                limited.append("bed")
                continue
            full = v.copy()
            full[arm.idx] = posed
            if _clearance(arm, full, tree, include_forearm=True) < ARM_CLEARANCE_M:
                limited.append("clearance")
                continue
            applied = {"hand": "bed", "abduction_deg": float(a), "elbow_flexion_deg": float(flex),
                       "forearm": pose.forearm, "asked_abduction_deg": float(pose.abduction_deg),
                       "asked_elbow_flexion_deg": float(pose.elbow_flexion_deg),
                       "limited_by": sorted(set(limited))}
            return full, arm.joints_after(r_u, r_e), applied
    raise PoseError(f"arm {arm.side}: no abduction/flexion at or below the asked one clears the torso and fits the bed")


def _pose_abdomen_arm(v, faces, arm: _Arm, pose: ArmPose, rig: Rig, joints: dict, tree: cKDTree,
                      pmi_xy: np.ndarray, xiphoid_y: float, fits) -> tuple[np.ndarray, dict, dict]:
    """Upper arm abducted (and its elbow lifted as little as needed), forearm laid on the skin
    of the abdomen towards the wrist target. Searches abduction upward and elbow lift from 0."""
    a0 = arm.abduction0_deg
    others = np.ones(len(faces), bool)
    own = (rig.arm(arm.side) > 0.3)
    others &= ~own[faces].any(axis=1)
    surface = _Surface(v, faces[others])
    midline_x = 0.5 * (joints["joint-l-clavicle"][0] + joints["joint-r-clavicle"][0])
    across, below = pose.hand_target_m
    fore = arm.fore_idx
    for below_try in (below, below + 0.03, below + 0.06):
        target_xy = np.array([midline_x + arm.sign * across, xiphoid_y - below_try])
        target_z = surface.height(target_xy[None])[0]
        if not np.isfinite(target_z):
            continue
        for a in np.arange(max(pose.abduction_deg, a0), 46.0, 4.0):
            for lift in np.arange(0.0, MAX_ELBOW_LIFT_DEG + 0.1, 6.0):
                r_z = _rz(arm.sign * (a - a0))
                u = r_z.apply(arm.el - arm.sh)
                r_u = _lift(u, lift) * r_z
                el_new = arm.elbow(r_u)
                wrist = np.array([*target_xy, target_z + 0.03])
                f_dir = wrist - el_new
                r_aim = _palm_down(arm, v, r_u, f_dir, _align(r_u.apply(arm.ha - arm.el), f_dir))
                upper_only = v.copy()
                upper_only[arm.idx] = arm.apply(v, r_u, Rotation.identity())
                if _clearance(arm, upper_only, tree, include_forearm=False) < ARM_CLEARANCE_M:
                    continue

                # Lowering the forearm onto the skin moves it little in plan view: a forearm
                # aimed over the PMI region is rejected before the search.
                if _covers_pmi(arm.apply(v, r_u, r_aim, fore), pmi_xy, slack_m=0.005):
                    continue

                def penetrates(delta_deg, r_aim=r_aim, f_dir=f_dir, r_u=r_u, idx=fore[::2]):
                    p = arm.apply(v, r_u, _lift(f_dir, delta_deg) * r_aim, idx)
                    return bool(surface.inside(p).any())

                # lower the forearm from its aim until it rests: the highest tilt that still
                # enters the body, plus a little
                lo, hi = -25.0, 25.0
                if not penetrates(lo) or penetrates(hi):
                    continue
                for _ in range(9):   # 0.1 deg: 0.4 mm at the wrist
                    mid = 0.5 * (lo + hi)
                    if penetrates(mid):
                        lo = mid
                    else:
                        hi = mid
                r_e = _lift(f_dir, hi + FOREARM_REST_MARGIN_DEG) * r_aim
                # the cheap checks first: how steep, where the wrist is
                j = arm.joints_after(r_u, r_e)
                wrist_j = j[f"joint-{arm.side}-hand"]
                fdir = wrist_j - j[f"joint-{arm.side}-elbow"]
                rise_deg = float(np.degrees(np.arcsin(np.clip(fdir[2] / np.linalg.norm(fdir), -1.0, 1.0))))
                if rise_deg > MAX_FOREARM_RISE_DEG:
                    continue
                under_wrist = surface.height(wrist_j[None, :2])[0]
                if not np.isfinite(under_wrist) or wrist_j[2] - under_wrist > MAX_WRIST_ABOVE_SKIN_M:
                    continue
                full = v.copy()
                full[arm.idx] = arm.apply(v, r_u, r_e)
                pf = full[fore]
                if (surface.inside(pf).any() or _covers_pmi(pf, pmi_xy)
                        or surface.distance(pf[::3]).min() > FOREARM_REST_GAP_M):
                    continue
                if not fits(full[arm.idx]):
                    continue
                # bend the wrist so the hand lies on the abdomen rather than going on up
                # along the forearm: from flat (-rise) towards straight, the lowest that stays out
                r_w = _bend_wrist(arm, v, r_u, r_e, f_dir, rise_deg, surface)
                full[arm.idx] = arm.apply(v, r_u, r_e, r_w=r_w)
                pf = full[fore]
                if surface.inside(pf).any() or _covers_pmi(pf, pmi_xy):
                    continue
                elbow_angle = _angle_deg(j[f"joint-{arm.side}-hand"] - j[f"joint-{arm.side}-elbow"],
                                         j[f"joint-{arm.side}-elbow"] - arm.sh)
                if elbow_angle > MAX_ELBOW_FLEXION_DEG:
                    continue
                applied = {"hand": "abdomen", "abduction_deg": float(a), "elbow_lift_deg": float(lift),
                           "forearm_rise_deg": rise_deg,
                           "elbow_flexion_deg": elbow_angle, "hand_target_m": [float(across), float(below_try)],
                           "asked_abduction_deg": float(pose.abduction_deg),
                           "asked_hand_target_m": list(pose.hand_target_m)}
                return full, j, applied
    raise PoseError(f"arm {arm.side}: no forearm rest on the abdomen clears the torso and the PMI region")


def pose_body(v: np.ndarray, faces: np.ndarray, joints: dict, rig: Rig, posture: Posture,
              pmi_xy: np.ndarray, xiphoid_y: float, fits=None) -> PosedBody:
    """Re-pose a lowered body (vertices v in {P}); `fits(side, arm_vertices) -> bool` is the
    bed's limit (e.g. the robot-side arm must stay on the mattress). Raises PoseError."""
    fits = fits or (lambda side, p: True)
    v, joints = flex_neck(v, joints, rig, posture.neck_flexion_deg)
    joints = dict(joints)
    tree = _torso_tree(v, rig)
    applied = {"neck_flexion_deg": float(posture.neck_flexion_deg)}
    arms = {"l": posture.left, "r": posture.right}
    # Arms on the bed first, so that a forearm laid on the abdomen later can rest on another.
    for side in sorted(arms, key=lambda s: arms[s].hand == "abdomen"):
        pose = arms[side]
        arm = _Arm(rig, joints, side)
        limit = (lambda p, side=side: fits(side, p))
        if pose.hand == "bed":
            v, j, a = _pose_bed_arm(v, arm, pose, tree, limit)
        else:
            v, j, a = _pose_abdomen_arm(v, faces, arm, pose, rig, joints, tree, pmi_xy, xiphoid_y, limit)
        joints.update(j)
        applied["left" if side == "l" else "right"] = a
    head = rig.weights["head"] > 0.5
    return PosedBody(v, joints, applied, float(v[head, 2].min()))
