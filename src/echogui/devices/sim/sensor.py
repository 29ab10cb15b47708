"""The RPLIDAR C1 as a measurement model: when it samples, where the beam goes, what it returns.

Timing: the C1 samples at a fixed rate (5 kHz) while its head turns at about 10 Hz, so a
revolution holds about 500 samples and that number drifts with the motor speed. The rotation
rate here is f(t) = f0 (1 + A sin(2 pi t / P + psi)) with a random phase psi and a random
starting angle; the head angle is its closed-form integral, so any time - from an offline
capture or from the live emulator's clock - has one well-defined angle, and calls that tile a
time span continue the same revolutions.

Per sample (`C1Sensor.measure`), in this order:
1. the beam leaves at the reported (encoder) angle plus an angle jitter (sigma 0.05 deg); the
   reported angle is quantised like the wire's q6 (1/64 deg);
2. a centre ray and two rays at +-half the beam divergence (in the scan plane) are cast;
   where the two edge rays see surfaces more than `edge_threshold_m` apart the footprint
   straddles a depth edge, and with probability `mixed_pixel_p` the return is a mixed pixel:
   a range uniformly between the two surfaces (the "veil" points behind a body's outline);
3. no return (range 0) outside 0.05-12 m, beyond the grazing limit, or on a miss;
4. range noise N(0, (2.0 mm + 0.2 % r)^2); 1 % outliers offset uniformly within +-60 mm;
   1.5 % random dropouts (range 0, quality 0); the range is quantised like the wire's q2
   (0.25 mm);
5. quality (6 bits, 0-63): high for a near, head-on surface, lower for oblique or far ones;
   0 for no return.

Every parameter lives in `C1Model`; all randomness comes from one seeded generator, so the
same seed and the same sequence of calls give identical output.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from echogui.devices.sim.scene import Scene


@dataclass(frozen=True)
class C1Model:
    rotation_hz: float = 10.0
    rotation_drift: float = 0.005         # relative amplitude of the motor-speed drift
    drift_period_s: float = 7.0
    sample_rate_hz: float = 5000.0        # 500 samples per revolution at 10 Hz
    range_sigma_m: float = 0.002          # sigma = range_sigma_m + range_sigma_rel * r
    range_sigma_rel: float = 0.002
    angle_jitter_deg: float = 0.05
    dropout_p: float = 0.015
    outlier_p: float = 0.01
    outlier_m: float = 0.06               # outliers: r + U(-outlier_m, +outlier_m)
    min_range_m: float = 0.05
    max_range_m: float = 12.0
    beam_divergence_deg: float = 0.6      # full angle, in the scan plane
    edge_threshold_m: float = 0.03
    mixed_pixel_p: float = 0.5
    grazing_limit_deg: float = 84.0       # steeper incidence returns nothing
    quality_max: int = 63
    angle_quantum_deg: float = 1.0 / 64.0
    range_quantum_m: float = 0.00025

    def to_json(self) -> dict:
        return asdict(self)

    def range_sigma(self, r: np.ndarray) -> np.ndarray:
        return self.range_sigma_m + self.range_sigma_rel * np.asarray(r, dtype=float)


class C1Sensor:
    """A C1 in a scene. `t_origin` is when the head angle is the random start angle."""

    def __init__(self, scene: Scene | None, model: C1Model = C1Model(), seed: int = 0, t_origin: float = 0.0):
        self.scene = scene
        self.model = model
        self.rng = np.random.default_rng(seed)
        self.t_origin = float(t_origin)
        self.phase0_deg = float(self.rng.uniform(0.0, 360.0))
        self.drift_phase = float(self.rng.uniform(0.0, 2 * np.pi))
        self._next_k = None  # next sample index on the fixed-rate grid (sample_times)
        self._last_rev = None  # revolution count of the last sample handed out (angles_at)

    # ---------------------------------------------------------------- timing

    def head_angle_deg(self, t: np.ndarray) -> np.ndarray:
        """Unwrapped head angle (degrees, increasing) at times t."""
        m = self.model
        tau = np.asarray(t, dtype=float) - self.t_origin
        w = 2 * np.pi / m.drift_period_s
        turns = m.rotation_hz * (tau + m.rotation_drift / w * (np.cos(self.drift_phase) - np.cos(w * tau + self.drift_phase)))
        return self.phase0_deg + 360.0 * turns

    def _encode(self, unwrapped_deg: np.ndarray, unwrapped_prev_deg: np.ndarray):
        # Quantise before splitting into revolution and angle, so that an angle that rounds
        # up to 360 deg is reported as 0 deg of the next revolution, flag and all.
        q = self.model.angle_quantum_deg
        a = np.round(unwrapped_deg / q) * q
        a_prev = np.round(unwrapped_prev_deg / q) * q
        rev = np.floor(a / 360.0)
        start = rev > np.floor(a_prev / 360.0)
        angle = a - 360.0 * rev
        return angle, start, rev

    def sample_times(self, t0: float, t1: float):
        """Samples in [t0, t1) on the fixed-rate grid: (t, angle_deg, start_flag).

        Consecutive calls continue where the last one stopped (a t0 before that is moved up),
        so tiling a time span never repeats or skips a sample.
        """
        fs = self.model.sample_rate_hz
        k0 = int(np.ceil((t0 - self.t_origin) * fs - 1e-9))
        if self._next_k is not None:
            k0 = max(k0, self._next_k)
        k1 = int(np.ceil((t1 - self.t_origin) * fs - 1e-9))
        k = np.arange(k0, max(k0, k1), dtype=np.int64)
        self._next_k = max(k0, k1)
        t = self.t_origin + k / fs
        a = self.head_angle_deg(t)
        a_prev = self.head_angle_deg(t - 1.0 / fs)
        angle, start, _ = self._encode(a, a_prev)
        return t, angle, start

    def angles_at(self, t: np.ndarray):
        """Reported angle and start flag at arbitrary increasing times (the live emulator's
        clock): (angle_deg, start_flag). The flag is set on the first sample of each new
        revolution, counting from the previous call's last sample."""
        t = np.asarray(t, dtype=float)
        a = self.head_angle_deg(t)
        if t.size == 0:
            return np.zeros(0), np.zeros(0, dtype=bool)
        first_prev = self.head_angle_deg(t[:1] - 1.0 / self.model.sample_rate_hz)
        prev = np.concatenate([first_prev, a[:-1]])
        angle, start, rev = self._encode(a, prev)
        if self._last_rev is not None:
            start[0] = rev[0] > self._last_rev
        self._last_rev = float(rev[-1])
        return angle, start

    # ---------------------------------------------------------------- ranging

    def measure(self, T_B_L: np.ndarray, angle_deg: np.ndarray, t: np.ndarray | None = None):
        """(range_m (N,) float64, quality (N,) uint8) for beams from LiDAR poses T_B_L (N,4,4)
        (or one (4,4) for all) at reported angles angle_deg (N,); `t` (N,): the emission
        times, which a scene with a moving (breathing) body needs."""
        r, q, _ = self.measure_with_truth(T_B_L, angle_deg, t)
        return r, q

    def measure_with_truth(self, T_B_L: np.ndarray, angle_deg: np.ndarray, t: np.ndarray | None = None):
        """`measure` plus what only a simulator knows, per sample: {"geometry": the hit
        geometry's index into the scene's names (-1 a miss), "mixed": a mixed pixel,
        "outlier": an outlier, "hit_B": the centre ray's noise-free hit point in {B} (NaN
        for no return)}. Benchmarks score sample selection with it (never part of a contract
        capture)."""
        m = self.model
        ang = np.asarray(angle_deg, dtype=float).reshape(-1)
        n = ang.size
        T = np.asarray(T_B_L, dtype=float)
        if T.ndim == 2:
            T = np.broadcast_to(T, (n, 4, 4))
        rng = self.rng
        # Draw every random number for every sample, hit or not, so that the stream of
        # draws (and so the output) depends only on the number of samples.
        jitter = rng.normal(0.0, m.angle_jitter_deg, n)
        z_noise = rng.standard_normal(n)
        u_mix = rng.random(n)
        u_mix_p = rng.random(n)
        u_out = rng.random(n)
        u_out_off = rng.uniform(-m.outlier_m, m.outlier_m, n)
        u_drop = rng.random(n)
        if n == 0:
            return np.zeros(0), np.zeros(0, dtype=np.uint8), {
                "geometry": np.zeros(0, np.int32), "mixed": np.zeros(0, bool), "outlier": np.zeros(0, bool),
                "hit_B": np.zeros((0, 3))}

        fire = np.radians(ang + jitter)
        half = np.radians(0.5 * m.beam_divergence_deg)
        R = T[:, :3, :3]
        o = T[:, :3, 3]

        def dirs(a):
            d_L = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
            return np.einsum("nij,nj->ni", R, d_L)

        times = None if t is None else np.tile(np.asarray(t, dtype=float).reshape(-1), 3)
        hits = self.scene.cast(np.concatenate([o, o, o]),
                               np.concatenate([dirs(fire), dirs(fire - half), dirs(fire + half)]), times)
        r_c = hits.distance_m[:n]
        r_a = hits.distance_m[n:2 * n]
        r_b = hits.distance_m[2 * n:]
        cos_i = hits.cos_incidence[:n]

        r = r_c.copy()
        both = np.isfinite(r_a) & np.isfinite(r_b)
        lo = np.where(both, np.minimum(r_a, r_b), 0.0)
        hi = np.where(both, np.maximum(r_a, r_b), 0.0)
        mixed = both & (hi - lo > m.edge_threshold_m) & (u_mix_p < m.mixed_pixel_p)
        r = np.where(mixed, lo + u_mix * (hi - lo), r)

        valid = np.isfinite(r) & (cos_i >= np.cos(np.radians(m.grazing_limit_deg)))
        r = np.where(valid, r, 0.0)
        r = r + z_noise * m.range_sigma(r)
        outlier = u_out < m.outlier_p
        r = np.where(outlier, r + u_out_off, r)
        valid &= (u_drop >= m.dropout_p)
        valid &= (r >= m.min_range_m) & (r <= m.max_range_m)
        r = np.where(valid, np.round(r / m.range_quantum_m) * m.range_quantum_m, 0.0)

        # Quality: the C1's 6-bit signal strength. Head-on and near -> high; the sqrt keeps
        # moderately oblique surfaces well above the floor, as on the real device.
        far = np.clip(1.0 - np.where(valid, r, 0.0) / m.max_range_m, 0.0, 1.0)
        q = np.round(m.quality_max * (0.25 + 0.75 * np.sqrt(cos_i)) * (0.4 + 0.6 * far ** 2) / 1.0)
        quality = np.where(valid, np.clip(q, 1, m.quality_max), 0).astype(np.uint8)
        truth = {"geometry": np.where(valid, hits.geometry[:n], -1).astype(np.int32),
                 "mixed": mixed & valid, "outlier": outlier & valid,
                 "hit_B": np.where(valid[:, None], o + dirs(fire) * np.where(valid, r_c, 0.0)[:, None], np.nan)}
        return r, quality, truth

    def scan(self, t0: float, t1: float, T_B_L_at):
        """Samples in [t0, t1) with the LiDAR pose at each sample time from `T_B_L_at(t)`
        (-> (N,4,4)): (t, angle_deg, range_m, quality, start_flag)."""
        t, angle, r, q, start, _ = self.scan_with_truth(t0, t1, T_B_L_at)
        return t, angle, r, q, start

    def scan_with_truth(self, t0: float, t1: float, T_B_L_at):
        """`scan` plus the per-sample truth of `measure_with_truth`."""
        t, angle, start = self.sample_times(t0, t1)
        r, q, truth = self.measure_with_truth(T_B_L_at(t), angle, t)
        return t, angle, r, q, start, truth
