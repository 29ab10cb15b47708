"""Coherent point drift (non-rigid), Myronenko & Song, IEEE TPAMI 2010: the low-rank form,
written in numpy (deterministic). Used by the 'template' fit when `TemplateParams.nonrigid`."""

from __future__ import annotations

import numpy as np

def sqdist(A, B):
    return np.maximum((A * A).sum(1)[:, None] + (B * B).sum(1)[None, :] - 2.0 * A @ B.T, 0.0)


def gauss(A, B, beta):
    return np.exp(-sqdist(A, B) / (2.0 * beta ** 2))


def cpd_nonrigid(X: np.ndarray, Y: np.ndarray, beta: float, lam: float, w: float = 0.1, iterations: int = 40,
                 centres: np.ndarray | None = None, tol: float = 1e-5):
    """Move the points Y (M,3) onto X (N,3) by T(y) = y + Σ_k g(y, c_k) w_k.

    The displacement is spanned by Gaussians (width ``beta``) at ``centres`` (K,3) — the
    low-rank form of CPD — with CPD's regulariser λ tr(Wᵀ G_KK W); with centres = Y this is
    the original method. Returns (W (K,3), sigma², centres). Deterministic.
    ``w`` absorbs scan points the template does not cover."""
    X = np.asarray(X, float)
    Y = np.asarray(Y, float)
    C = Y if centres is None else np.asarray(centres, float)
    N, D = X.shape
    M = len(Y)
    G = gauss(Y, C, beta)          # (M, K)
    Gkk = gauss(C, C, beta)        # (K, K)
    W = np.zeros((len(C), D))
    TY = Y.copy()
    sigma2 = float(sqdist(Y, X).sum() / (D * M * N))
    prev = np.inf
    for _ in range(iterations):
        P = np.exp(-sqdist(TY, X) / (2 * sigma2))
        c = (2 * np.pi * sigma2) ** (D / 2) * w / (1 - w) * M / N
        P /= P.sum(0, keepdims=True) + c
        Pt1, P1 = P.sum(0), P.sum(1)
        Np = P1.sum()
        PX = P @ X
        A = G.T @ (G * P1[:, None]) + lam * sigma2 * Gkk + 1e-9 * np.eye(len(C))
        W = np.linalg.solve(A, G.T @ (PX - P1[:, None] * Y))
        TY = Y + G @ W
        sigma2 = float((Pt1 @ (X ** 2).sum(1) - 2 * np.sum(PX * TY) + P1 @ (TY ** 2).sum(1)) / (Np * D))
        sigma2 = max(sigma2, 1e-8)
        if abs(prev - sigma2) < tol * sigma2:
            break
        prev = sigma2
    return W, sigma2, C
