"""The affine Lie group: 2D affine motions as 3x3 matrices, 3D ones as 4x4 (eq. 3-5 of the X-ray paper).

An affine motion is M = [[A, t], [0, 1]] with A (k, k) invertible, k = 2 or 3. Its Lie
algebra element is X = log M = [[L, b], [0, 0]]. The paper regresses log-motions and maps
them back with exp ("Lie group exponential map", eq. 5), following Tuzel, Porikli & Meer
(CVPR 2008). The paper allows d = 6 (12) independent parameters or all 9 (16) matrix
coefficients; we use the independent ones (the algebra's bottom row is identically zero,
so regressing it would only fit a constant zero). The coordinate order of a vector
y (d,) is the k x k block L row-major, then b: y = (L_00, L_01, [L_02,] L_10, ..., b_0, b_1[, b_2]).

All functions are batched over leading axes.
"""

from __future__ import annotations

import numpy as np


def n_params(k: int) -> int:
    """d, the number of independent affine parameters in dimension k (6 for 2D, 12 for 3D)."""
    return k * k + k


def hat(y: np.ndarray, k: int) -> np.ndarray:
    """Algebra vector(s) y (..., k*k + k) -> algebra matrix (..., k+1, k+1) (zero bottom row)."""
    y = np.asarray(y, float)
    if y.shape[-1] != n_params(k):
        raise ValueError(f"an affine algebra vector in {k}D has {n_params(k)} entries, got {y.shape[-1]}")
    X = np.zeros(y.shape[:-1] + (k + 1, k + 1))
    X[..., :k, :k] = y[..., : k * k].reshape(y.shape[:-1] + (k, k))
    X[..., :k, k] = y[..., k * k:]
    return X


def vee(X: np.ndarray) -> np.ndarray:
    """Algebra matrix (..., k+1, k+1) -> vector (..., k*k + k); the inverse of `hat`."""
    X = np.asarray(X, float)
    k = X.shape[-1] - 1
    return np.concatenate([X[..., :k, :k].reshape(X.shape[:-2] + (k * k,)), X[..., :k, k]], axis=-1)


def exp(X: np.ndarray) -> np.ndarray:
    """Matrix exponential of algebra element(s) X (..., n, n) -> group element(s) (eq. 5).

    Scaling and squaring, batched: X / 2^s has 1-norm <= 1/2 (one s for the whole batch),
    its exponential is the Taylor polynomial of degree 18 (truncation < 1e-22 relative),
    squared s times. Equal to scipy.linalg.expm to round-off, without its per-matrix
    Python loop (timings: experiments/results/notes/tracking_performance.md). The bottom
    row of an affine result is set exactly to (0, ..., 0, 1).
    """
    X = np.asarray(X, float)
    n = X.shape[-1]
    if np.all(X[..., :, : n - 1] == 0.0) and np.all(X[..., -1, :] == 0.0):
        # Pure translations (translation-only hypotheses): exp is exact and trivial.
        E = np.broadcast_to(np.eye(n), X.shape).copy()
        E[..., : n - 1, -1] = X[..., : n - 1, -1]
        return E
    norm = float(np.max(np.sum(np.abs(X), axis=-2), initial=0.0))
    s = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    A = X / 2.0**s
    eye = np.eye(X.shape[-1])
    E = np.broadcast_to(eye, X.shape).copy()
    for j in range(18, 0, -1):
        E = eye + (A @ E) / j
    for _ in range(s):
        E = E @ E
    if np.all(X[..., -1, :] == 0.0):
        E[..., -1, :] = 0.0
        E[..., -1, -1] = 1.0
    return E


def _sqrtm_db(M: np.ndarray, iterations: int = 60, tol: float = 1e-14) -> np.ndarray:
    """Principal square roots of a batch (N, n, n) by the Denman-Beavers iteration."""
    Y, Z = M.copy(), np.broadcast_to(np.eye(M.shape[-1]), M.shape).copy()
    for _ in range(iterations):
        Yi, Zi = np.linalg.inv(Y), np.linalg.inv(Z)
        Y_next, Z = 0.5 * (Y + Zi), 0.5 * (Z + Yi)
        done = np.max(np.abs(Y_next - Y)) <= tol * max(1.0, np.max(np.abs(Y_next)))
        Y = Y_next
        if done:
            break
    return Y


def log(M: np.ndarray) -> np.ndarray:
    """Principal matrix logarithm of affine motion(s) M (..., k+1, k+1) -> algebra (..., k+1, k+1).

    Inverse scaling and squaring: take square roots (Denman-Beavers) until M is within
    0.05 of the identity, sum the Mercator series log(I + E) to 30 terms (error < 1e-30),
    and scale back by 2^s. A real logarithm exists only when the linear block A has no
    eigenvalue on the closed negative real axis (no reflection, no half-turn); otherwise
    raises ValueError. Well inside that set (the small incremental motions of the paper)
    exp(log(M)) = M to round-off.
    """
    M = np.asarray(M, float)
    if M.ndim < 2 or M.shape[-1] != M.shape[-2] or M.shape[-1] not in (3, 4):
        raise ValueError(f"log expects affine matrices (..., 3, 3) or (..., 4, 4), got shape {M.shape}")
    k = M.shape[-1] - 1
    flat = M.reshape((-1, k + 1, k + 1))
    bottom = np.zeros(k + 1)
    bottom[-1] = 1.0
    if not np.allclose(flat[:, k, :], bottom, atol=1e-12):
        raise ValueError("log expects affine matrices, whose bottom row is (0, ..., 0, 1)")
    eig = np.linalg.eigvals(flat[:, :k, :k])
    on_negative_axis = (np.abs(eig.imag) <= 1e-12 * np.maximum(1.0, np.abs(eig.real))) & (eig.real <= 0.0)
    if np.any(on_negative_axis):
        raise ValueError("affine matrix has no real logarithm: its linear part has an eigenvalue "
                         "on the closed negative real axis (a reflection, a half-turn or a singular map)")
    eye = np.eye(k + 1)
    R = flat.copy()
    s = 0
    while np.max(np.abs(R - eye)) > 0.05 and s < 60:
        R = _sqrtm_db(R)
        s += 1
    E = R - eye
    out = np.zeros_like(E)
    power = np.broadcast_to(eye, E.shape).copy()
    for j in range(1, 31):
        power = power @ E
        out += ((-1.0) ** (j + 1) / j) * power
    out *= 2.0**s
    out[:, k, :] = 0.0
    return out.reshape(M.shape)


def translation(t: np.ndarray) -> np.ndarray:
    """Pure translation(s) t (..., k) -> affine matrices (..., k+1, k+1)."""
    t = np.asarray(t, float)
    k = t.shape[-1]
    M = np.broadcast_to(np.eye(k + 1), t.shape[:-1] + (k + 1, k + 1)).copy()
    M[..., :k, k] = t
    return M
