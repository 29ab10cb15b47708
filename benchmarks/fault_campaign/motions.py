"""Motions: random targets and paths through the safety gate (hypothesis), with NaN, inf, huge
values, non-rigid matrices, odd speeds and targets inside the bed or the body.

The envelope is the work cell's (`DEFAULT_LAYOUT.safety_hints()`) with a phantom's body as
the obstacle cloud, as the app sets it after a scan. Every approval is checked again by an
independent reading of the envelope: the straight line (moveL) or the joint-space line
(moveJ, through forward kinematics) re-sampled every millimetre must stay in the box, behind
the head plane, the clearance above the bed, the body box and every obstacle point within
the clearance radius; speeds within the limits; joints within their limits. Counted:
approvals, refusals (SafetyViolation), other exceptions, approvals outside the envelope.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from echogui.core.geometry import make_T
from echogui.core.phantoms import load_phantom
from echogui.core.planning import DEFAULT_LAYOUT
from echogui.devices.robot import kinematics as kin
from echogui.devices.robot.trajectory import JointPath, LinearPath
from echogui.devices.safety import SafetyConfig, SafetyEnvelope, SafetyViolation

CFG = SafetyConfig(**DEFAULT_LAYOUT.safety_hints())
Q0 = kin.default_start_q()
T0 = kin.DEFAULT_START_TCP
DOWN = kin.tool_down_rotation()


def body_points() -> np.ndarray:
    ph = load_phantom("male_average")
    v = ph.vertices @ ph.T_B_P[:3, :3].T + ph.T_B_P[:3, 3]
    return v[v[:, 2] > np.percentile(v[:, 2], 40)]  # the front and sides: what a scan sees


class Independent:
    """The envelope written out again from the config, with exact obstacle clearance."""

    def __init__(self, cfg: SafetyConfig, obstacles: np.ndarray):
        self.c = cfg
        self.obs = obstacles
        self.tree = cKDTree(obstacles[:, :2])

    def inside(self, p: np.ndarray) -> np.ndarray:
        c = self.c
        ok = np.all((p >= np.array(c.workspace_min_m) - 1e-9) & (p <= np.array(c.workspace_max_m) + 1e-9), axis=1)
        n = np.array(c.head_plane_normal, float)
        ok &= (p - np.array(c.head_plane_point_m)) @ (n / np.linalg.norm(n)) <= 1e-9
        ok &= p[:, 2] >= c.bed_top_z_m + c.min_clearance_m - 1e-9
        if c.body_box_min_m is not None:
            lo, hi, r = np.array(c.body_box_min_m), np.array(c.body_box_max_m), c.min_clearance_m
            over = np.all((p[:, :2] >= lo[:2] - r) & (p[:, :2] <= hi[:2] + r), axis=1)
            ok &= ~over | (p[:, 2] >= hi[2] + r - 1e-9)
        for k, near in enumerate(self.tree.query_ball_point(p[:, :2], c.min_clearance_m)):
            if near and p[k, 2] - self.obs[near, 2].max() < c.min_clearance_m - 1e-9:
                ok[k] = False
        return ok


def _coord(lo, hi):
    return st.one_of(st.floats(lo, hi), st.floats(lo, hi), st.floats(lo, hi),
                     st.floats(allow_nan=True, allow_infinity=True),
                     st.sampled_from([1e6, -1e6, 1e300, -1e300, 1e4, np.nan, np.inf, -np.inf]))


@st.composite
def _speed(draw, lo=0.001, hi=0.4):
    """Mostly a valid speed; sometimes NaN, inf, zero, negative, huge, a string, None, a list."""
    if draw(st.integers(0, 7)):
        return draw(st.floats(lo, hi))
    return draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                          st.sampled_from([0.0, -0.1, 1e300, "0.1", None, True, [0.1]])))


def _acc():
    return _speed(0.01, 1.5)


@st.composite
def rotations(draw):
    kind = draw(st.sampled_from(["tool down tilted"] * 6 + ["random", "shear", "scale", "mirror", "junk"]))
    rv = np.array([draw(st.floats(-0.7, 0.7)), draw(st.floats(-0.7, 0.7)), draw(st.floats(-3.2, 3.2))])
    R = DOWN @ Rotation.from_rotvec(rv).as_matrix()
    if kind == "random":
        R = Rotation.from_rotvec(rv * 3).as_matrix()
    elif kind == "shear":
        R = R @ np.array([[1, draw(st.floats(-0.2, 0.2)), 0], [0, 1, 0], [0, 0, 1]])
    elif kind == "scale":
        R = R * draw(st.floats(0.9, 1.1))
    elif kind == "mirror":
        R = R @ np.diag([1.0, 1.0, -1.0])
    elif kind == "junk":
        R = np.array(draw(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=9, max_size=9))
                     ).reshape(3, 3)
    return R


@st.composite
def poses(draw, near_body: np.ndarray):
    lo, hi = np.array(CFG.workspace_min_m), np.array(CFG.workspace_max_m)
    where = draw(st.sampled_from(["reachable"] * 6 + ["cell"] * 3 + ["body", "bed", "anywhere"]))
    if where == "reachable":  # where the app's own motions go: around the start pose, tool down
        p = T0[:3, 3] + [draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.25, 0.2)), draw(st.floats(-0.3, 0.1))]
        rv = [draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.3, 0.3)), draw(st.floats(-0.5, 0.5))]
        return make_T(DOWN @ Rotation.from_rotvec(rv).as_matrix(), p)
    if where == "body":  # on, in or just above the body
        p = near_body[draw(st.integers(0, len(near_body) - 1))] + [0.0, 0.0, draw(st.floats(-0.05, 0.06))]
    elif where == "bed":
        p = np.array([draw(st.floats(lo[0], hi[0])), draw(st.floats(lo[1], hi[1])),
                      CFG.bed_top_z_m + draw(st.floats(-0.05, 0.05))])
    elif where == "anywhere":
        p = np.array([draw(_coord(-2, 2)) for _ in range(3)], dtype=object).astype(float)
    else:
        p = np.array([draw(st.floats(lo[k] - 0.1, hi[k] + 0.1)) for k in range(3)])
    T = make_T(draw(rotations()), p)
    if draw(st.integers(0, 20)) == 0:
        T[3] = [draw(st.floats(-1, 1)), 0.0, 0.0, draw(st.floats(0, 8))]
    return T


def run(n: int, seed: int = 0) -> dict:
    obstacles = body_points()
    env = SafetyEnvelope(CFG)
    env.update_obstacles(obstacles)
    ind = Independent(CFG, obstacles)
    c = {"examples": 0, "linear": 0, "joint": 0, "approved": 0, "refused": 0, "exceptions": 0, "outside": 0}
    examples: list[str] = []

    def verify(m) -> bool:
        if m.kind == "linear":
            path = LinearPath(m.T_from, m.T_to)
            s = np.linspace(0, 1, max(2, int(math.ceil(path.translation_m / 0.001)) + 1))
            P = path.poses(s)[:, :3, 3]
            fast = m.speed > CFG.max_tcp_speed_m_s + 1e-12 or m.acc > CFG.max_tcp_acc_m_s2 + 1e-12
        else:
            path = JointPath(m.q_from, m.q_to)
            s = np.linspace(0, 1, max(2, int(math.ceil(path.length * (kin.REACH_M + 0.25) / 0.001)) + 1))
            P = kin.fk_batch(path.qs(s), kin.tcp_transform(CFG.tcp_offset_m))[:, :3, 3]
            fast = m.speed > CFG.max_joint_speed_rad_s + 1e-12 or m.acc > CFG.max_joint_acc_rad_s2 + 1e-12
        jl = np.array(CFG.joint_limits_rad)
        joints_ok = np.all((m.q_path >= jl[:, 0] - 1e-9) & (m.q_path <= jl[:, 1] + 1e-9))
        return bool(ind.inside(P).all()) and not fast and joints_ok

    def attempt(fn, label):
        c["examples"] += 1
        try:
            m = fn()
        except SafetyViolation:
            c["refused"] += 1
            return
        except Exception as exc:  # noqa: BLE001 - the gate must refuse, never fail otherwise
            c["exceptions"] += 1
            if len(examples) < 5:
                examples.append(f"{label}: {type(exc).__name__}: {exc}")
            return
        c["approved"] += 1
        if not verify(m):
            c["outside"] += 1
            if len(examples) < 5:
                examples.append(f"{label}: approved {m.kind} to {np.round(m.T_to[:3, 3], 3).tolist()} outside")

    body = obstacles[obstacles[:, 2] > np.percentile(obstacles[:, 2], 70)]
    n_lin = max(1, int(n * 0.8))

    @settings(max_examples=n_lin, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(target=poses(body), start=st.one_of(st.just(None), st.just(None), st.just(None), poses(body)),
           v=_speed(), a=_acc(),
           use_q=st.booleans())
    def linear(target, start, v, a, use_q):
        c["linear"] += 1
        T_from = T0 if start is None else start
        q_from = Q0 if start is None and use_q else None
        attempt(lambda: env.approve_linear(T_from, target, v, a, q_from=q_from), "moveL")

    joint_delta = st.lists(st.one_of(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2),
                                     st.floats(allow_nan=True, allow_infinity=True)), min_size=6, max_size=6)

    @settings(max_examples=max(1, n - n_lin), derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(dq=joint_delta, v=_speed(0.01, 1.2), a=_acc(), wrong_shape=st.integers(0, 30))
    def joint(dq, v, a, wrong_shape):
        c["joint"] += 1
        q_to = Q0 + np.array(dq)
        if wrong_shape == 0:
            q_to = q_to[:5]
        attempt(lambda: env.approve_joint(Q0, q_to, v, a), "moveJ")

    linear()
    joint()
    targets = {"gate approvals outside the envelope": (c["outside"], 0),
               "gate exceptions other than a refusal": (c["exceptions"], 0)}
    return {"counts": c, "examples": examples, "targets": targets}


def report(res: dict) -> list[str]:
    c = res["counts"]
    lines = [f"{c['examples']} motions ({c['linear']} moveL, {c['joint']} moveJ): approved {c['approved']}, "
             f"refused {c['refused']}, other exceptions {c['exceptions']}, approved outside the envelope "
             f"{c['outside']}"]
    return lines + [f"  e.g. {e}" for e in res["examples"]]
