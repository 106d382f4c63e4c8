"""Stage 5's moving least squares fit, compiled: one pass over the points (twin.surface.cloud.mls_smooth).

Per point, over its K neighbours (Breitkopf et al. 2005): Gaussian weights w = exp(-d^2 / h^2)
(normalized), the weighted centroid and covariance, its eigenvectors (ascending: the smallest is
the local plane's normal), the weighted quadratic height w(u, v) = a + b u + c v + d u^2 + e uv
+ f v^2 over that plane from its normal equations, and the point moved onto the quadratic with
the quadratic's normal. The same operations as the vectorized numpy formulation it replaces,
summed in another order, so the points agree to float64 rounding (tests/test_surface_cloud.py
keeps that formulation as the reference). The fit is invariant to the eigenvectors' signs and
to their rotation within a degenerate plane, so LAPACK's choices there do not matter.

Why compiled: numpy built (N, K) and (N, 6, 6) temporaries in ~40 array passes, 0.4-0.6 s for
the ~33k points of a default frame set, a third of the faithful path (issue 16); this loop
holds each point's sums in registers.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_BASIS = np.array([(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2)], np.int64)
"""Exponents (a, b) of u^a v^b: 1, u, v, u^2, uv, v^2."""


@numba.njit(cache=True, nogil=True, error_model="numpy")
def mls_fit(points, neighbors, distances, radius_m, max_slope):
    """(moved (N, 3), normal (N, 3) unit, unoriented) of float64 points, their (N, K) neighbour
    indices and distances (m). Where the quadratic's slope exceeds max_slope (tan of its angle
    to the local plane) or its height exceeds radius_m, the plane's projection is kept."""
    n, k = neighbors.shape
    moved = np.empty((n, 3))
    normal = np.empty((n, 3))
    local = np.empty((k, 3))
    weights = np.empty(k)
    ata = np.empty((6, 6))
    atb = np.empty(6)
    pu = np.empty(5)
    pv = np.empty(5)
    for i in range(n):
        total = 0.0
        for j in range(k):
            weights[j] = math.exp(-(distances[i, j] / radius_m) ** 2)
            total += weights[j]
        center = np.zeros(3)
        for j in range(k):
            weights[j] /= total
            for a in range(3):
                center[a] += weights[j] * points[neighbors[i, j], a]
        cov = np.zeros((3, 3))
        for j in range(k):
            for a in range(3):
                local[j, a] = points[neighbors[i, j], a] - center[a]
            for a in range(3):
                for b in range(3):
                    cov[a, b] += weights[j] * local[j, a] * local[j, b]
        _, vecs = np.linalg.eigh(cov)                     # ascending: vecs[:, 0] is the normal
        e1, e2, nrm = vecs[:, 1].copy(), vecs[:, 2].copy(), vecs[:, 0].copy()
        moment = np.zeros((5, 5))                         # sum w u^a v^b, a + b <= 4
        atb[:] = 0.0
        for j in range(k):
            u = local[j, 0] * e1[0] + local[j, 1] * e1[1] + local[j, 2] * e1[2]
            v = local[j, 0] * e2[0] + local[j, 1] * e2[1] + local[j, 2] * e2[2]
            h = local[j, 0] * nrm[0] + local[j, 1] * nrm[1] + local[j, 2] * nrm[2]
            pu[0], pv[0] = weights[j], 1.0
            for a in range(1, 5):
                pu[a] = pu[a - 1] * u
                pv[a] = pv[a - 1] * v
            for a in range(5):
                for b in range(5 - a):
                    moment[a, b] += pu[a] * pv[b]
            for r in range(6):
                atb[r] += pu[_BASIS[r, 0]] * pv[_BASIS[r, 1]] * h
        for r in range(6):
            for c in range(6):
                ata[r, c] = moment[_BASIS[r, 0] + _BASIS[c, 0], _BASIS[r, 1] + _BASIS[c, 1]]
            ata[r, r] += 1e-12
        coef = np.linalg.solve(ata, atb)
        q = points[i] - center
        qu = q[0] * e1[0] + q[1] * e1[1] + q[2] * e1[2]
        qv = q[0] * e2[0] + q[1] * e2[1] + q[2] * e2[2]
        height = coef[0] + coef[1] * qu + coef[2] * qv + coef[3] * qu ** 2 + coef[4] * qu * qv + coef[5] * qv ** 2
        du = coef[1] + 2 * coef[3] * qu + coef[4] * qv
        dv = coef[2] + coef[4] * qu + 2 * coef[5] * qv
        if math.hypot(du, dv) > max_slope or abs(height) > radius_m:
            height, du, dv = 0.0, 0.0, 0.0
        length = 0.0
        for a in range(3):
            moved[i, a] = center[a] + e1[a] * qu + e2[a] * qv + nrm[a] * height
            normal[i, a] = nrm[a] - e1[a] * du - e2[a] * dv
            length += normal[i, a] ** 2
        length = math.sqrt(length)
        for a in range(3):
            normal[i, a] /= length
    return moved, normal
