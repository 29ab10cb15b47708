"""The fitted surface on known shapes: noise taken out, normals true, off-surface returns
dropped, the sampling kept."""

import numpy as np
import pytest

from echogui.core.surface_fit import SurfaceFitParams, fit_surface


def _dome(n=12000, radius=0.25, half=0.15, sigma=0.003, seed=0):
    """Samples of a sphere cap (radius 25 cm, like a chest's curvature) seen from above, with
    range-like noise along z."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-half, half, (n, 2))
    z = np.sqrt(radius ** 2 - (xy ** 2).sum(axis=1)) - radius
    true = np.c_[xy, z]
    return true, true + np.c_[np.zeros((n, 2)), rng.normal(0.0, sigma, n)]


def _sphere_distance(p, radius=0.25):
    return np.abs(np.linalg.norm(p - [0.0, 0.0, -radius], axis=1) - radius)


def test_noise_is_taken_out_and_normals_are_true():
    true, noisy = _dome()
    fit = fit_surface(noisy, np.array([0.0, 0.0, 1.0]))
    inner = np.all(np.abs(noisy[fit.keep][:, :2]) < 0.12, axis=1)  # away from the patch's edge
    before = np.sqrt(np.mean(_sphere_distance(noisy) ** 2))
    after = np.sqrt(np.mean(_sphere_distance(fit.points[inner]) ** 2))
    assert 0.0024 < before < 0.0031  # the z noise, seen along the radial direction
    assert after < 0.25 * before, (before, after)
    radial = (fit.points + [0.0, 0.0, 0.25]) / np.linalg.norm(fit.points + [0.0, 0.0, 0.25], axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(fit.normals * radial, axis=1), -1, 1)))
    assert np.median(ang[inner]) < 4.0 and np.all(fit.normals[:, 2] > 0)
    # the robust scale is the noise's
    assert np.median(fit.sigma_m[fit.keep]) == pytest.approx(0.003, rel=0.25)
    # one output point per kept input point, nearly all kept
    assert len(fit.points) == fit.keep.sum() > 0.99 * len(noisy)


def test_returns_off_the_surface_are_dropped_and_the_fit_ignores_them():
    true, noisy = _dome(seed=1)
    rng = np.random.default_rng(2)
    # a veil: returns 1-6 cm behind the surface (mixed pixels between it and what is behind)
    veil = true[rng.choice(len(true), 300, replace=False)] - [0.0, 0.0, 1.0] * rng.uniform(0.01, 0.06, (300, 1))
    fit = fit_surface(np.r_[noisy, veil], np.array([0.0, 0.0, 1.0]))
    assert fit.keep[len(noisy):].mean() < 0.05
    assert fit.keep[:len(noisy)].mean() > 0.99
    inner = np.all(np.abs(fit.points[:, :2]) < 0.12, axis=1)
    assert np.sqrt(np.mean(_sphere_distance(fit.points[inner]) ** 2)) < 0.001


def test_a_flank_keeps_one_normal_orientation():
    """A vertical wall (a flank seen from the side): its node normals are across `outward`;
    the blended normals must not cancel."""
    rng = np.random.default_rng(3)
    pts = np.c_[rng.normal(0.0, 0.002, 6000), rng.uniform(-0.1, 0.1, 6000), rng.uniform(0.0, 0.15, 6000)]
    fit = fit_surface(pts, np.array([0.0, 0.0, 1.0]))
    assert np.median(np.abs(fit.normals[:, 0])) > 0.99
    assert np.sqrt(np.mean(fit.points[:, 0] ** 2)) < 0.0007


def test_deterministic_and_degenerate_inputs():
    _, noisy = _dome(n=3000, seed=4)
    a = fit_surface(noisy, np.array([0.0, 0.0, 1.0]))
    b = fit_surface(noisy.copy(), np.array([0.0, 0.0, 1.0]))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.keep, b.keep)
    # too sparse for any quadric: nothing kept, no exception
    sparse = fit_surface(noisy[:8], np.array([0.0, 0.0, 1.0]), SurfaceFitParams())
    assert len(sparse.points) == 0 and not sparse.keep.any()
