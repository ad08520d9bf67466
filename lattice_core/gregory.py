"""Bicubic Gregory patch basis (20 control points) with analytic first derivatives.

Control-point slots of one sub-patch (docs/rounding.md §2.2): slot ``4 * j + i`` holds the Bezier
point b_ij of the 4x4 net; the four inner slots (1,1), (2,1), (2,2), (1,2) hold the face points that
belong to the v = 0 / v = 0 / v = 1 / v = 1 boundaries (f00_v, f30_v, f33_v, f03_v), and slots
16..19 hold their partners on the u boundaries (f00_u, f30_u, f33_u, f03_u). Each inner Bezier point
is the rational blend of its two face points, so the basis depends on (u, v) only: the same (S, 20)
matrices serve every sub-patch of every mesh.
"""

from __future__ import annotations

import numpy as np

N_CONTROL = 20
SLOT_F00_U, SLOT_F30_U, SLOT_F33_U, SLOT_F03_U = 16, 17, 18, 19


def slot(i: int, j: int) -> int:
    return 4 * j + i


def _bernstein(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    s = 1.0 - t
    b = np.stack([s**3, 3 * t * s**2, 3 * t**2 * s, t**3], axis=-1)
    db = np.stack([-3 * s**2, 3 * s**2 - 6 * t * s, 6 * t * s - 3 * t**2, 3 * t**2], axis=-1)
    return b, db


def _blend(p, q, dp_du, dp_dv, dq_du, dq_dv):
    """lambda = p / (p + q) and its partial derivatives; 1/2 (and flat) where p + q == 0.

    p + q vanishes only at the patch corner where the blended point's Bernstein weight is zero
    too, so the value chosen there does not matter; it must only stay finite.
    """
    total = p + q
    ok = total > 1e-100
    safe = np.where(ok, total, 1.0)
    lam = np.where(ok, p / safe, 0.5)
    lam_u = np.where(ok, (dp_du * q - p * dq_du) / (safe * safe), 0.0)
    lam_v = np.where(ok, (dp_dv * q - p * dq_dv) / (safe * safe), 0.0)
    return lam, lam_u, lam_v


def basis(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Gregory basis at parameters (u, v).

    Returns (W, Wu, Wv), each (S, 20): S(u,v) = W @ C, dS/du = Wu @ C, dS/dv = Wv @ C for the
    (20, 3) control points C of one sub-patch in slot order.
    """
    u = np.asarray(u, dtype=np.float64).ravel()
    v = np.asarray(v, dtype=np.float64).ravel()
    bu, dbu = _bernstein(u)
    bv, dbv = _bernstein(v)
    W = np.zeros((len(u), N_CONTROL))
    Wu = np.zeros_like(W)
    Wv = np.zeros_like(W)
    for j in range(4):
        for i in range(4):
            k = slot(i, j)
            W[:, k] = bu[:, i] * bv[:, j]
            Wu[:, k] = dbu[:, i] * bv[:, j]
            Wv[:, k] = bu[:, i] * dbv[:, j]
    one, zero = np.ones_like(u), np.zeros_like(u)
    # (inner slot, partner slot, p, q, dp/du, dp/dv, dq/du, dq/dv): the _v face point gets
    # weight p / (p + q), its _u partner q / (p + q).
    blends = [
        (slot(1, 1), SLOT_F00_U, u, v, one, zero, zero, one),
        (slot(2, 1), SLOT_F30_U, 1 - u, v, -one, zero, zero, one),
        (slot(2, 2), SLOT_F33_U, 1 - u, 1 - v, -one, zero, zero, -one),
        (slot(1, 2), SLOT_F03_U, u, 1 - v, one, zero, zero, -one),
    ]
    for inner, partner, p, q, pu, pv, qu, qv in blends:
        w, wu, wv = W[:, inner].copy(), Wu[:, inner].copy(), Wv[:, inner].copy()
        lam, lam_u, lam_v = _blend(p, q, pu, pv, qu, qv)
        W[:, inner] = w * lam
        W[:, partner] = w * (1 - lam)
        Wu[:, inner] = wu * lam + w * lam_u
        Wu[:, partner] = wu * (1 - lam) - w * lam_u
        Wv[:, inner] = wv * lam + w * lam_v
        Wv[:, partner] = wv * (1 - lam) - w * lam_v
    return W, Wu, Wv


def grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Parameters of the (n+1) x (n+1) tessellation grid, sample s = j * (n + 1) + i."""
    t = np.arange(n + 1) / n
    v, u = np.meshgrid(t, t, indexing="ij")
    return u.ravel(), v.ravel()
