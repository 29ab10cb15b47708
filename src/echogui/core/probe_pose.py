"""From the mapped template point to the probe pose (II-C, last paragraph).

p_S is the preprocessed-cloud point nearest to the mapped template point; n_S is the PCA
normal (eigenvector of the smallest eigenvalue) of the cloud's points within
``normal_radius_m`` of p_S (at least its k = 30 nearest neighbours), turned to point out of
the body (toward the anterior axis). The probe frame has z into the body
(−n_S) and x along the head axis projected onto the tangent plane, so the probe's marker
side is predictable for the operator. The pre-contact pose sits ``standoff_m`` out along
n_S with the same orientation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from echogui.core.errors import InputError
from echogui.core.geometry import make_T, orthonormal_frame, parse_axis


@dataclass(frozen=True)
class ProbePoseParams:
    k_neighbours: int = 30
    # The paper's k = 30 covers ~11 mm on the 4 mm preprocessed grid, where what is left of
    # the C1's noise tilts the normal most: 20 mm (~80 points) took the probe normal's error
    # to the true normal at the PMI from 4.2 to 3.6 deg (median, 33 simulated trials); the
    # chest's curvature costs more beyond (benchmarks/accuracy.py, Table II).
    normal_radius_m: float = 0.020
    standoff_m: float = 0.05


@dataclass
class ProbePose:
    point_m: np.ndarray        # p_S (3,)
    normal: np.ndarray         # n_S (3,), unit, out of the body
    T_B_probe: np.ndarray      # 4x4, z into the body
    T_B_precontact: np.ndarray
    neighbours: np.ndarray     # the points used for the PCA (for display)
    index: int                 # index of p_S in the cloud


def pca_normal(points: np.ndarray, outward: np.ndarray) -> np.ndarray:
    q = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(q.T @ q)
    n = vecs[:, 0]
    return n if n @ outward >= 0 else -n


def probe_pose(points: np.ndarray, template_point_B: np.ndarray, head_axis: str = "+y", anterior_axis: str = "+z",
               params: ProbePoseParams = ProbePoseParams(), tree: cKDTree | None = None) -> ProbePose:
    pts = np.asarray(points, float)
    if len(pts) < max(params.k_neighbours, 3):
        raise InputError(f"only {len(pts)} surface points: need at least {params.k_neighbours} for the normal")
    head, anterior = parse_axis(head_axis), parse_axis(anterior_axis)
    tree = tree or cKDTree(pts)
    _, i = tree.query(np.asarray(template_point_B, float))
    p_S = pts[i]
    _, nb = tree.query(p_S, k=params.k_neighbours)
    nb = np.atleast_1d(nb)
    if params.normal_radius_m > 0:
        within = np.asarray(tree.query_ball_point(p_S, params.normal_radius_m), dtype=np.int64)
        if within.size > nb.size:
            nb = np.sort(within)
    neighbours = pts[nb]
    n_S = pca_normal(neighbours, anterior)
    R = orthonormal_frame(-n_S, head)
    T = make_T(R, p_S)
    T_pre = make_T(R, p_S + params.standoff_m * n_S)
    return ProbePose(point_m=p_S, normal=n_S, T_B_probe=T, T_B_precontact=T_pre, neighbours=neighbours, index=int(i))
