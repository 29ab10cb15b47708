"""Breathing: the front of the chest and abdomen rising and falling while the LiDAR samples.

The displacement of body vertex i at time t is
    d_i(t) = A * w_i * 0.5 * sin(2 pi f t + phi) * anterior,
A the peak-to-peak rise (2-10 mm), f the breathing rate, w_i in [0, 1] a smooth weight: 1 on
the front of the chest and abdomen, 0 on the back, the arms, the neck and head, tapering over
the flanks (with the height of the skin above the bed) and at the clavicles and the pubis. The
static mesh is the mean state (sin = 0), so the ground-truth PMI needs no breathing correction;
its amplitude is A * w at the PMI.

The ray caster does not rebuild the mesh for each sample. It casts on the static mesh and
moves each body hit to the displaced surface to first order: the hit's triangle, translated by
the displacement d at the hit (barycentric w), meets the ray at r + (n.d) / (n.dir). That is
exact where the weight is uniform over the triangle. Against a re-cast of the displaced mesh
(benchmarks/breathing.py, 10 mm breathing at the top of a breath, 20,000 rays over the
chest): median 0.000 mm, p95 0.2 mm, p99 1.1 mm; 0.7 % of the body hits beyond 2 mm, at
grazing incidence or where the raised surface hides another part. Cost: 35-53 ms instead of
25-34 ms for a 90,000-ray cast; re-building the body's BVH costs 12-14 ms each time, i.e.
seconds for a capture re-built every few tens of ms.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

MAX_CORRECTION_FACTOR = 3.0   # |range change| <= this x |displacement| (grazing hits)


@dataclass(frozen=True)
class Breathing:
    amplitude_m: float = 0.0      # peak-to-peak rise of the chest/abdomen front, 0 = still
    rate_bpm: float = 15.0
    phase_rad: float = 0.0
    abdominal_share: float = 0.5  # 0 chest only ... 1 abdomen only; 0.5 both fully

    def __post_init__(self):
        if not 0.0 <= self.amplitude_m <= 0.02:
            raise ValueError(f"breathing amplitude_m must be in 0..0.02, got {self.amplitude_m}")
        if not 4.0 <= self.rate_bpm <= 40.0:
            raise ValueError(f"breathing rate_bpm must be in 4..40, got {self.rate_bpm}")
        if not 0.0 <= self.abdominal_share <= 1.0:
            raise ValueError(f"abdominal_share must be in 0..1, got {self.abdominal_share}")

    def to_json(self) -> dict:
        return asdict(self)

    def level(self, t: np.ndarray) -> np.ndarray:
        """A * 0.5 * sin(2 pi f t + phi): the signed rise (metres) where w = 1."""
        return self.amplitude_m * 0.5 * np.sin(2.0 * np.pi * self.rate_bpm / 60.0 * np.asarray(t, float)
                                               + self.phase_rad)


def _smoothstep(x, a: float, b: float):
    s = np.clip((np.asarray(x, float) - a) / (b - a), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def breathing_weights(v: np.ndarray, still: np.ndarray, levels: dict, abdominal_share: float) -> np.ndarray:
    """Per-vertex weight in [0, 1] on a posed body in {P} (bed top z = 0, +y head, +z anterior).

    `still` (V,) in [0, 1]: how much a vertex belongs to parts that do not breathe (arms,
    shoulder blend, neck and head). `levels`: y of the xiphisternal junction ('xiphoid'), the
    sternoclavicular joints ('clavicle') and the pelvis joint ('pelvis')."""
    y, z = v[:, 1], v[:, 2]
    yx, yc, yp = levels["xiphoid"], levels["clavicle"], levels["pelvis"]
    chest = _smoothstep(y, yx - 0.08, yx - 0.02) * (1.0 - _smoothstep(y, yc - 0.05, yc + 0.01))
    abdomen = _smoothstep(y, yp, yp + 0.08) * (1.0 - _smoothstep(y, yx - 0.02, yx + 0.05))
    g = np.clip(min(1.0, 2.0 * (1.0 - abdominal_share)) * chest + min(1.0, 2.0 * abdominal_share) * abdomen, 0.0, 1.0)
    # Height of the front skin at each level (1 cm bins over the parts that breathe): the
    # weight grows from the bed to the front, so the back and the lowest flanks stay still.
    body = still < 0.5
    bins = np.floor(y / 0.01).astype(np.int64)
    lo = bins.min()
    top = np.zeros(bins.max() - lo + 1)
    np.maximum.at(top, bins[body] - lo, z[body])
    front = np.maximum(top[bins - lo], 0.05)
    h = _smoothstep(z / front, 0.25, 0.85)
    # arms, shoulders, neck: still once they are a third theirs (a smooth taper at the armpit)
    return np.clip(g * h * (1.0 - _smoothstep(still, 0.05, 0.35)), 0.0, 1.0)


class BreathingMotion:
    """The scene's hook (`Scene.motion`): moves hits on one geometry to the breathing surface."""

    def __init__(self, breathing: Breathing, weights: np.ndarray, faces: np.ndarray, geometry: int,
                 anterior_B: np.ndarray):
        self.breathing = breathing
        self.weights = np.asarray(weights, dtype=float)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.geometry = int(geometry)
        self.anterior_B = np.asarray(anterior_B, dtype=float) / np.linalg.norm(anterior_B)

    def correct(self, t: np.ndarray, distance_m: np.ndarray, geometry: np.ndarray, prim: np.ndarray,
                uv: np.ndarray, normals: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Ranges moved to the displaced surface (first order, see the module docstring)."""
        on = geometry == self.geometry
        if not on.any() or self.breathing.amplitude_m == 0.0:
            return distance_m
        t = np.broadcast_to(np.asarray(t, float), distance_m.shape)[on]
        tri = self.faces[prim[on]]
        bary = np.column_stack([1.0 - uv[on, 0] - uv[on, 1], uv[on, 0], uv[on, 1]])
        w = np.einsum("nk,nk->n", bary, self.weights[tri])
        rise = self.breathing.level(t) * w                     # along anterior, metres
        n = normals[on]
        n_dot_d = np.einsum("ij,ij->i", n, directions[on])
        n_dot_a = n @ self.anterior_B
        safe = np.where(np.abs(n_dot_d) > 1e-6, n_dot_d, np.copysign(1e-6, n_dot_d + 1e-300))
        dr = np.clip(rise * n_dot_a / safe, -MAX_CORRECTION_FACTOR * np.abs(rise), MAX_CORRECTION_FACTOR * np.abs(rise))
        out = distance_m.copy()
        out[on] = distance_m[on] + dr
        return out

    def displaced(self, vertices_B: np.ndarray, t: float) -> np.ndarray:
        """The body's vertices at time t (what a re-cast would use)."""
        return vertices_B + (self.breathing.level(t) * self.weights)[:, None] * self.anterior_B
