"""One MakeHuman body as a triangle mesh in metres, arms lowered, lying supine on the bed.

MakeHuman's axes already are the patient frame of the contract once the body lies down:
+x the body's left, +y towards the head, +z anterior (out of the chest, up from the bed).
So lying supine needs no rotation, only a translation: the phantom frame {P} has its origin
on the bed's top surface, at the middle of its width and length; the body's midline is x = 0,
the crown of the head is HEAD_TOP_Y_M, the lowest skin point of the back sinks
BED_SINK_M into the mattress and whatever lies below z = 0 is pressed flat onto it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from .mpfb import Assets, Macro, blend

DM_TO_M = 0.1                # MakeHuman base-mesh units are decimetres
HEAD_TOP_Y_M = 0.92          # crown of the head, 8 cm from the head end of a 2.0 m bed
BED_SINK_M = 0.008           # how far the back is pressed into the mattress
ARM_CLEARANCE_M = 0.015      # smallest gap between a lowered arm and the torso / hips

# Bones of MakeHuman's default rig, per arm segment ("{s}" = L or R).
UPPER_ARM = ("upperarm01.{s}", "upperarm02.{s}")
FOREARM = ("lowerarm01.{s}", "lowerarm02.{s}", "wrist.{s}",
           *(f"metacarpal{i}.{{s}}" for i in range(1, 5)),
           *(f"finger{i}-{j}.{{s}}" for i in range(1, 6) for j in range(1, 4)))
SHOULDER_BLEND = ("shoulder01.{s}",)   # turns half as far as the upper arm: smooths the armpit
# Joint cubes reported in the phantom files (those further down the arms are not followed).
KEPT_JOINTS = tuple(f"joint-{s}-{j}" for s in "lr" for j in ("clavicle", "scapula", "shoulder", "elbow", "hand")) \
    + ("joint-neck", "joint-spine-1", "joint-spine-2", "joint-spine-3", "joint-spine-4", "joint-pelvis")


@dataclass
class Body:
    """The body mesh in {P} and what the landmarks need."""

    vertices: np.ndarray        # (13380, 3) float64, metres, {P}; indices = hm08 indices
    faces: np.ndarray           # (F, 3) int64
    joints: dict[str, np.ndarray]   # joint cube centroids, {P}, after posing
    arm_weight: np.ndarray      # (13380,) skinning weight of the arm bones (0 torso … 1 arm)
    chest_wall_vertices: np.ndarray  # same body without the breast targets (for the nipple level)
    stack: list[tuple[str, float]]
    pose: dict[str, float]      # the arm angles chosen, degrees


def triangulate(quads: np.ndarray) -> np.ndarray:
    return np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]]).reshape(2, -1, 3) \
        .transpose(1, 0, 2).reshape(-1, 3)


def _bone_weights(assets: Assets, n: int, names: tuple[str, ...], side: str) -> np.ndarray:
    w = np.zeros(n)
    for name in names:
        idx, ww = assets.bone_weights[name.format(s=side)]
        keep = idx < n
        np.add.at(w, idx[keep], ww[keep])
    return w


def _total_weights(assets: Assets, n: int) -> np.ndarray:
    w = np.zeros(n)
    for idx, ww in assets.bone_weights.values():
        keep = idx < n
        np.add.at(w, idx[keep], ww[keep])
    return w


def _align(a: np.ndarray, b: np.ndarray) -> Rotation:
    """The smallest rotation taking direction a onto direction b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        return Rotation.identity()
    return Rotation.from_rotvec(axis / s * np.arctan2(s, c))


def _direction(side_sign: float, abduction_deg: float, drop_deg: float) -> np.ndarray:
    """Arm direction: down the body (-y), `abduction` out to the side, `drop` towards the bed."""
    a, d = np.radians(abduction_deg), np.radians(drop_deg)
    return np.array([side_sign * np.sin(a) * np.cos(d), -np.cos(a) * np.cos(d), -np.sin(d)])


class _ArmPoser:
    """Linear-blend skinning of one arm with MakeHuman's default-rig weights."""

    def __init__(self, assets: Assets, v: np.ndarray, joints: dict, side: str, total: np.ndarray):
        n = len(v)
        lr = "l" if side == "L" else "r"
        self.sign = 1.0 if side == "L" else -1.0
        self.v = v
        safe = np.where(total > 0, total, 1.0)
        self.w_upper = _bone_weights(assets, n, UPPER_ARM, side) / safe
        self.w_fore = _bone_weights(assets, n, FOREARM, side) / safe
        self.w_half = _bone_weights(assets, n, SHOULDER_BLEND, side) / safe
        self.sh = joints[f"joint-{lr}-shoulder"]
        self.el = joints[f"joint-{lr}-elbow"]
        self.ha = joints[f"joint-{lr}-hand"]
        self.moving = np.flatnonzero(self.w_upper + self.w_fore + self.w_half > 1e-6)

    def transform(self, upper: tuple[float, float], fore: tuple[float, float]):
        """Rotations (shoulder, elbow) for the two segment directions."""
        r_u = _align(self.el - self.sh, _direction(self.sign, *upper))
        el_new = self.sh + r_u.apply(self.el - self.sh)
        r_e = _align(r_u.apply(self.ha - self.el), _direction(self.sign, *fore))
        return r_u, r_e, el_new

    def apply(self, upper, fore, idx: np.ndarray) -> np.ndarray:
        """Posed positions of the vertices `idx`."""
        r_u, r_e, el_new = self.transform(upper, fore)
        p = self.v[idx]
        r_half = Rotation.from_rotvec(0.5 * r_u.as_rotvec())
        wu, wf, wh = self.w_upper[idx, None], self.w_fore[idx, None], self.w_half[idx, None]
        rest = 1.0 - wu - wf - wh
        p_u = self.sh + r_u.apply(p - self.sh)
        p_f = el_new + (r_e * r_u).apply(p - self.el)
        p_h = self.sh + r_half.apply(p - self.sh)
        return rest * p + wu * p_u + wf * p_f + wh * p_h

    def joints_after(self, upper, fore) -> dict[str, np.ndarray]:
        r_u, r_e, el_new = self.transform(upper, fore)
        return {"elbow": el_new, "hand": el_new + (r_e * r_u).apply(self.ha - self.el)}


def _bisect(f, lo: float, hi: float, iters: int = 18) -> float:
    """Root of an increasing f on [lo, hi], clamped to the ends."""
    if f(lo) >= 0:
        return lo
    if f(hi) <= 0:
        return hi
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if f(mid) < 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def _lower_arm(poser: _ArmPoser, torso_tree: cKDTree, z_bed: float) -> tuple[tuple, tuple]:
    """Arm by the side, clear of the torso, upper arm and forearm resting on the bed."""
    upper_idx = np.flatnonzero(poser.w_upper > 0.5)
    fore_idx = np.flatnonzero(poser.w_fore > 0.5)
    # The olecranon rests on the bed with the upper arm; the forearm's own contact is further out.
    fore_far = fore_idx[np.linalg.norm(poser.v[fore_idx] - poser.el, axis=1) > 0.08]
    # Skip the armpit: near the shoulder the arm always touches the chest wall.
    far = np.linalg.norm(poser.v[upper_idx] - poser.sh, axis=1) > 0.12
    upper_far = upper_idx[far]

    def lowest(idx, upper, fore):
        return poser.apply(upper, fore, idx)[:, 2].min() - z_bed

    chosen_upper = None
    for abd in np.arange(4.0, 40.01, 1.0):
        drop = _bisect(lambda d: -lowest(upper_idx, (abd, d), (abd, d)), -10.0, 60.0)
        gap = torso_tree.query(poser.apply((abd, drop), (abd, drop), upper_far))[0].min()
        if gap >= ARM_CLEARANCE_M:
            chosen_upper = (float(abd), float(drop))
            break
    if chosen_upper is None:
        raise RuntimeError("cannot lower the upper arm clear of the torso")
    for abd in np.arange(chosen_upper[0], 45.01, 1.0):
        drop = _bisect(lambda d: -lowest(fore_far, chosen_upper, (abd, d)), -30.0, 60.0)
        gap = torso_tree.query(poser.apply(chosen_upper, (abd, drop), fore_idx))[0].min()
        if gap >= ARM_CLEARANCE_M:
            return chosen_upper, (float(abd), float(drop))
    raise RuntimeError("cannot lower the forearm clear of the torso and hips")


def build_body(assets: Assets, macro: Macro, extra_targets: tuple = (),
               keep_joints: tuple = KEPT_JOINTS) -> Body:
    """`extra_targets`: local targets [(name, weight)] on top of the macros (the population);
    `keep_joints`: the joint cubes reported (the population also keeps `joint-head`)."""
    all_dm, stack = blend(assets, macro, extra_targets)
    body_idx = assets.groups["body"]
    n = len(body_idx)
    if not np.array_equal(body_idx, np.arange(n)):
        raise RuntimeError("expected the hm08 body vertices to come first")
    all_m = all_dm * DM_TO_M
    joint_names = [g for g in assets.groups if g.startswith("joint-")]
    joints = {g: assets.joint_dm(all_m, g) for g in joint_names}
    v = all_m[:n].copy()

    # The same body without its breast targets: where the chest wall (male) nipple sits.
    wall = v.copy()
    for name, w in stack:
        if name.startswith("breast/"):
            idx, off = assets.target(name)
            keep = idx < n
            np.add.at(wall, idx[keep], -w * off[keep] * DM_TO_M)

    total = _total_weights(assets, n)
    posers = [_ArmPoser(assets, v, joints, s, total) for s in ("L", "R")]
    arm_w = sum(p.w_upper + p.w_fore for p in posers)
    torso = np.flatnonzero(arm_w + sum(p.w_half for p in posers) < 0.02)
    z_bed = v[torso, 2].min()
    tree = cKDTree(v[torso])

    pose = {}
    posed = v.copy()
    for side, poser in zip(("left", "right"), posers):
        upper, fore = _lower_arm(poser, tree, z_bed)
        posed[poser.moving] += poser.apply(upper, fore, poser.moving) - v[poser.moving]
        lr = side[0]
        after = poser.joints_after(upper, fore)
        joints[f"joint-{lr}-elbow"], joints[f"joint-{lr}-hand"] = after["elbow"], after["hand"]
        pose.update({f"{side}_upper_arm_abduction_deg": upper[0], f"{side}_upper_arm_drop_deg": upper[1],
                     f"{side}_forearm_abduction_deg": fore[0], f"{side}_forearm_drop_deg": fore[1]})
    joints = {k: joints[k] for k in keep_joints}
    shift = np.array([0.0, HEAD_TOP_Y_M - posed[:, 1].max(), -z_bed - BED_SINK_M])
    posed += shift
    wall += shift
    posed[:, 2] = np.maximum(posed[:, 2], 0.0)   # the mattress flattens what sinks into it
    joints = {k: p + shift for k, p in joints.items()}
    faces = triangulate(assets.body_quads)
    return Body(posed, faces, joints, np.clip(arm_w, 0.0, 1.0), wall, stack, pose)
