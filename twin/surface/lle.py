"""Respiration representation by locally linear embedding (stage 12): Algorithm 2 and eq. 4.

Algorithm 2 of the surface paper (Roweis & Saul 2000 LLE on the frames' occupancy vectors):
K nearest neighbours of each frame, barycentric reconstruction weights W, the bottom
eigenvectors of M = (I - W)^T (I - W) after the constant one, psi = {psi_2 .. psi_{d+1}}
(numbered psi_1 .. psi_d here), d "considering the contribution rate of eigenvalue".

The arithmetic is scikit-learn's `LocallyLinearEmbedding(method="standard")` (its
`barycenter_weights`: C = Z Z^T, C += reg * trace(C) I, w = C^-1 1 / sum; and M), done on the
exact pairwise distances so that it is fast and its ties are defined; a test checks it
against `LocallyLinearEmbedding` on tie-free data. What binary occupancy adds, and what is
done about it:

- Voxels that never change over the sequence are dropped first: they add nothing to any
  distance or local Gram matrix, so the embedding is unchanged (exact).
- Frames with the same occupancy vector are one point: LLE assumes distinct samples. With
  exact duplicates a frame is "reconstructed" by its own copies (scikit-learn even drops the
  wrong neighbour, assuming the first one is the point itself), and more than K copies of a
  pattern cut the neighbour graph into islands whose indicators fill the null space. The
  periodic phantom at 10 Hz has 64 patterns in 600 frames: |r| with the tumor fell to
  0.1-0.4 without this. LLE runs on the distinct patterns; every frame gets its pattern's
  coordinates (identical inputs, identical output).
- Squared distances between binary vectors are integers (Hamming distances), so many
  candidate neighbours tie. Ties are broken by a stable neighbour order, not by jittering
  the data: among patterns at the same distance the one first seen nearer in time wins,
  then the earlier one (`tie_break="time"`); `"index"` (the patterns' lexicographic order,
  arbitrary but deterministic) is kept to measure the effect. The weights use the exact
  distances, so no tie-break ever changes the geometry, only which neighbours are used.
- Local Gram matrices come from the distances by polarization,
  C_jk = (d_ij + d_ik - d_jk) / 2, which is exactly Z Z^T without touching the vectors.

Dimension d (Algorithm 2 step 12). The paper does not define the "contribution rate" of an
LLE eigenvalue. In LLE the smallest eigenvalues carry the embedding (lambda_j measures how
badly psi_j is reconstructed from the neighbours), so the contribution of dimension j is
taken as its share of the inverse eigenvalues, c_j = lambda_j^-1 / sum_k lambda_k^-1 over
the n_components computed (10, as the paper's Table 1), and d is the smallest count whose
cumulative share reaches `contribution` (0.75). On the phantom's sequences this keeps one
dimension, the paper's own conclusion (Table 1: one dimension with |r| > 0.5), as the
largest-eigengap rule does (experiments/results/notes/surface_lle.md).

Orientation: eigenvectors have no sign; each psi_j is turned so that it correlates
positively with the voxel count (V), so that psi rises on inhalation like V does.

PCA of the same vectors is the compared baseline (`fit_pca`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp
from scipy.linalg import eigh
from scipy.sparse.csgraph import connected_components
from scipy.sparse.linalg import eigsh

from twin.surface.voxel import SurfaceInputError

TieBreak = Literal["time", "index"]

DENSE_EIGEN_MAX = 800
"""Up to this many distinct patterns M is diagonalized densely (LAPACK); above it, its bottom
eigenpairs come from ARPACK in shift-invert mode on the sparse M: faster, and its
eigenpairs agree with LAPACK's (figures: experiments/results/notes/surface_lle.md)."""


@dataclass(frozen=True, kw_only=True)
class LLEParams:
    """Algorithm 2's settings."""

    n_neighbors: int = 12
    """K, neighbours per frame. The paper gives none; 12 is Roweis & Saul's choice for their
    face images (on the phantom |r| depends little on K:
    experiments/results/notes/surface_lle.md)."""
    n_components: int = 10
    """Dimensions computed, psi_1 .. psi_n (the paper's Table 1 computed 10)."""
    reg: float = 1e-3
    """Regularization of the local Gram matrices, relative to their trace (scikit-learn's default)."""
    contribution: float = 0.75
    """d: the fewest dimensions whose cumulative inverse-eigenvalue share reaches this."""
    tie_break: TieBreak = "time"
    """Order among equidistant neighbours: "time" (nearest first occurrence, then earlier),
    or "index" (the patterns' lexicographic order)."""

    def __post_init__(self) -> None:
        if self.n_neighbors < 2:
            raise SurfaceInputError(f"LLE n_neighbors = {self.n_neighbors}; allowed: >= 2")
        if self.n_components < 1:
            raise SurfaceInputError(f"LLE n_components = {self.n_components}; allowed: >= 1")
        if not (self.reg > 0 and np.isfinite(self.reg)):
            raise SurfaceInputError(f"LLE reg = {self.reg}; allowed: a positive number")
        if not (0 < self.contribution <= 1):
            raise SurfaceInputError(f"LLE contribution = {self.contribution}; allowed: (0, 1]")
        if self.tie_break not in ("time", "index"):
            raise SurfaceInputError(f"LLE tie_break = {self.tie_break!r}; allowed: 'time', 'index'")


def _check_vectors(vectors: np.ndarray, what: str = "occupancy vectors") -> np.ndarray:
    X = np.asarray(vectors)
    if X.ndim != 2 or X.shape[0] == 0 or X.shape[1] == 0:
        raise SurfaceInputError(f"{what} must be (n_frames, n_voxels), got shape {X.shape}")
    if X.dtype == bool:
        return X
    if not np.all(np.isfinite(X)):
        raise SurfaceInputError(f"{what} contain NaN/inf; allowed: binary occupancy (bool or 0/1)")
    if not np.all((X == 0) | (X == 1)):
        raise SurfaceInputError(f"{what} must be binary occupancy (bool or 0/1), got values in [{X.min()}, {X.max()}]")
    return X.astype(bool)


def _unique_rows(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(first, inverse, lex_rank): first frame of each distinct row, ordered by that frame;
    each frame's pattern index; each pattern's rank in lexicographic order."""
    packed = np.ascontiguousarray(np.packbits(X, axis=1))
    rows = packed.view(np.dtype((np.void, packed.shape[1]))).ravel()
    _, first, inverse = np.unique(rows, return_index=True, return_inverse=True)
    by_time = np.argsort(first, kind="stable")
    rank = np.empty_like(by_time)
    rank[by_time] = np.arange(len(by_time))
    return first[by_time], rank[inverse.ravel()], by_time


def hamming_sq(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(len(A), len(B)) exact squared Euclidean (= Hamming) distances between binary rows.

    float32 products are exact for integers below 2^24, i.e. vectors of < 16.7 M voxels."""
    a, b = A.astype(np.float32), B.astype(np.float32)
    G = a @ b.T
    d = a.sum(axis=1)[:, None] + b.sum(axis=1)[None, :] - 2.0 * G
    return np.rint(d).astype(np.int64)


def _neighbors(D: np.ndarray, k: int, order_key: np.ndarray | None) -> np.ndarray:
    """(n, k) nearest neighbours of each row of the square distance matrix D, self excluded,
    ties broken by order_key[i, j] (smaller first), then by j."""
    n = len(D)
    if order_key is None:
        key = np.array(D, dtype=np.float64)
        key[np.arange(n), np.arange(n)] = np.inf
    else:
        span = int(order_key.max()) + 1
        key = np.asarray(D, np.int64) * span + order_key  # exact int64: distance first, order second
        key[np.arange(n), np.arange(n)] = np.iinfo(np.int64).max
    part = np.argpartition(key, k - 1, axis=1)[:, :k]
    rows = np.arange(n)[:, None]
    # argpartition does not order within the k; a stable sort on (key, index) does
    sub = key[rows, part]
    order = np.lexsort((part, sub), axis=1)
    return part[rows, order]


def barycenter_weights_from_distances(d_to_nbrs: np.ndarray, D_nbrs: np.ndarray, reg: float) -> np.ndarray:
    """Algorithm 2 steps 7-8, scikit-learn's `barycenter_weights` from squared distances.

    d_to_nbrs: (n, K) squared distance from each point to its K neighbours; D_nbrs: (n, K, K)
    squared distances among them. C_jk = (d_j + d_k - D_jk) / 2 is the local Gram matrix
    Z Z^T of the centred neighbours; C += R I with R = reg * trace(C) (reg if the trace is 0);
    w = C^-1 1, normalized to sum 1. Returns (n, K) weights."""
    d = d_to_nbrs.astype(np.float64)
    C = 0.5 * (d[:, :, None] + d[:, None, :] - D_nbrs.astype(np.float64))
    trace = np.trace(C, axis1=1, axis2=2)
    R = np.where(trace > 0, reg * trace, reg)
    K = d.shape[1]
    C[:, np.arange(K), np.arange(K)] += R[:, None]
    w = np.linalg.solve(C, np.ones((len(d), K, 1)))[:, :, 0]
    return w / w.sum(axis=1, keepdims=True)


def _bottom_eigenpairs(M: sp.csr_array, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k + 1 smallest eigenpairs of the symmetric PSD matrix M, ascending."""
    n = M.shape[0]
    if n <= DENSE_EIGEN_MAX:
        lam, vec = eigh(M.toarray(), subset_by_index=(0, k))
        return lam, vec
    # Shift-invert just below 0: M - sigma I is positive definite although M is singular.
    scale = float(M.diagonal().mean())
    v0 = np.random.default_rng(0).uniform(0.5, 1.5, n)  # fixed: deterministic ARPACK start
    lam, vec = eigsh(M.tocsc(), k=k + 1, sigma=-1e-9 * scale, which="LM", v0=v0, tol=1e-12)
    order = np.argsort(lam)
    return lam[order], vec[:, order]


def contribution_rates(eigenvalues: np.ndarray) -> np.ndarray:
    """(D,) inverse-eigenvalue shares c_j = lambda_j^-1 / sum lambda_k^-1 (see module docstring)."""
    lam = np.maximum(np.asarray(eigenvalues, float), np.finfo(float).tiny)
    inv = 1.0 / lam
    return inv / inv.sum()


def choose_dimension(eigenvalues: np.ndarray, contribution: float) -> int:
    """Algorithm 2 step 12: the smallest d whose cumulative contribution reaches `contribution`."""
    c = np.cumsum(contribution_rates(eigenvalues))
    return int(np.searchsorted(c, contribution - 1e-12) + 1)


def eigengap_dimension(eigenvalues: np.ndarray) -> int:
    """The alternative rule: d at the largest ratio lambda_{d+1} / lambda_d."""
    lam = np.maximum(np.asarray(eigenvalues, float), np.finfo(float).tiny)
    if len(lam) < 2:
        return 1
    return int(np.argmax(lam[1:] / lam[:-1]) + 1)


def _orient(Y: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Flip each column of Y to correlate positively with reference (n,)."""
    r = reference - reference.mean()
    sign = np.sign((Y - Y.mean(axis=0)).T @ r)
    sign[sign == 0] = 1.0
    return Y * sign


@dataclass
class LLEResult:
    """Algorithm 2's output for one sequence, and what `transform` needs for new frames."""

    psi: np.ndarray
    """(n_frames, n_components) psi_1 .. psi_D per frame (unit-norm eigenvectors over the
    distinct patterns, scikit-learn's scale), oriented with V."""
    eigenvalues: np.ndarray
    """(n_components,) eigenvalues of M for psi_1 .. psi_D, ascending."""
    contribution: np.ndarray
    """(n_components,) inverse-eigenvalue shares."""
    d: int
    """Dimensions kept (Algorithm 2 step 12)."""
    params: LLEParams
    varying: np.ndarray
    """(n_voxels,) bool: the voxels that change over the fit sequence (the rest are dropped)."""
    constant_value: np.ndarray
    """(n_voxels,) bool: each voxel's value in the fit sequence (meaningful where not varying)."""
    patterns: np.ndarray
    """(n_patterns, n_varying) bool: the distinct frames on the varying voxels, by first occurrence."""
    pattern_of_frame: np.ndarray
    """(n_frames,) int: each frame's pattern."""
    pattern_psi: np.ndarray
    """(n_patterns, n_components) the embedding of each pattern (oriented)."""
    pattern_distances: np.ndarray = field(repr=False)
    """(n_patterns, n_patterns) int64 squared distances among patterns."""
    fit_s: float = 0.0
    """Wall time of the fit, s."""

    @property
    def n_patterns(self) -> int:
        return len(self.patterns)

    def transform(self, vectors: np.ndarray) -> np.ndarray:
        """psi (m, n_components) of new frames (m, n_voxels) in the fitted embedding: each frame
        is reconstructed from its K nearest fit patterns and takes their weighted coordinates
        (scikit-learn's `LocallyLinearEmbedding.transform`, on the full vectors: a voxel that
        was constant in the fit but differs now adds the same distance to every pattern)."""
        X = _check_vectors(vectors)
        if X.shape[1] != len(self.varying):
            raise SurfaceInputError(f"frames have {X.shape[1]} voxels; this embedding was fitted on {len(self.varying)}")
        K = self.params.n_neighbors
        off = np.count_nonzero(X[:, ~self.varying] != self.constant_value[~self.varying], axis=1)
        d = hamming_sq(X[:, self.varying], self.patterns) + off[:, None]
        # new frames: ties broken by the pattern's order (first occurrence in the fit)
        nbrs = np.lexsort((np.broadcast_to(np.arange(self.n_patterns), d.shape), d), axis=1)[:, :K]
        rows = np.arange(len(X))[:, None]
        D_nbrs = self.pattern_distances[nbrs[:, :, None], nbrs[:, None, :]]
        w = barycenter_weights_from_distances(d[rows, nbrs], D_nbrs, self.params.reg)
        return np.einsum("mk,mkc->mc", w, self.pattern_psi[nbrs])


def lle_from_distances(D: np.ndarray, params: LLEParams, order_key: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Standard LLE on a square matrix of squared distances between distinct points.

    Returns (Y (n, n_components) unit-norm bottom eigenvectors after the constant one,
    eigenvalues (n_components,)). order_key (n, n) int breaks distance ties (smaller first)."""
    n, K, D_out = len(D), params.n_neighbors, params.n_components
    if n <= K:
        raise SurfaceInputError(f"LLE with n_neighbors = {K} needs more than {K} distinct frames, got {n}")
    if n < D_out + 2:
        raise SurfaceInputError(f"LLE to {D_out} dimensions needs at least {D_out + 2} distinct frames, got {n}")
    nbrs = _neighbors(D, K, order_key)
    rows = np.arange(n)[:, None]
    graph = sp.csr_array((np.ones(n * K), nbrs.ravel(), np.arange(0, n * K + 1, K)), shape=(n, n))
    n_parts, _ = connected_components(graph, directed=False)
    if n_parts > 1:
        raise SurfaceInputError(
            f"LLE neighbour graph falls apart into {n_parts} pieces with n_neighbors = {K}; "
            "allowed: a sequence whose frames form one connected family (raise n_neighbors)")
    w = barycenter_weights_from_distances(D[rows, nbrs], D[nbrs[:, :, None], nbrs[:, None, :]], params.reg)
    W = sp.csr_array((w.ravel(), nbrs.ravel(), np.arange(0, n * K + 1, K)), shape=(n, n))
    I_W = sp.eye_array(n, format="csr") - W
    M = (I_W.T @ I_W).tocsr()
    lam, vec = _bottom_eigenpairs(M, D_out)
    return vec[:, 1:], lam[1:]


def fit_lle(vectors: np.ndarray, params: LLEParams = LLEParams()) -> LLEResult:
    """Algorithm 2 of the surface paper on Algorithm 1's output.

    vectors: (n_frames, n_voxels) bool occupancy vectors B'(t) in time order (the time order
    only breaks ties). Returns psi for every frame, the eigenvalues, their contribution
    rates and d. Raises SurfaceInputError when there are too few distinct frames for K
    neighbours, when no voxel changes, or when the neighbour graph is not connected.
    """
    t0 = time.perf_counter()
    X = _check_vectors(vectors)
    n = len(X)
    any_on, all_on = X.any(axis=0), X.all(axis=0)
    varying = any_on & ~all_on
    if not varying.any():
        raise SurfaceInputError(f"no voxel changes over the {n} frames; LLE needs a moving surface")
    X_varying = X[:, varying]
    first, pattern_of_frame, lex_rank = _unique_rows(X_varying)
    patterns = X_varying[first]
    D = hamming_sq(patterns, patterns)
    if params.tie_break == "time":
        f = first.astype(np.int64)
        gap = np.abs(f[:, None] - f[None, :])
        order_key = 2 * gap + (f[None, :] > f[:, None])
    else:
        order_key = np.broadcast_to(lex_rank.astype(np.int64), D.shape)
    Y, lam = lle_from_distances(D, params, order_key)
    Y = _orient(Y, patterns.sum(axis=1).astype(float))
    return LLEResult(
        psi=Y[pattern_of_frame], eigenvalues=lam, contribution=contribution_rates(lam),
        d=choose_dimension(lam, params.contribution), params=params, varying=varying,
        constant_value=all_on, patterns=patterns, pattern_of_frame=pattern_of_frame,
        pattern_psi=Y, pattern_distances=D, fit_s=time.perf_counter() - t0)


def feature_vector(volume_m3: np.ndarray, area_m2: np.ndarray, psi: np.ndarray, m: int) -> np.ndarray:
    """Eq. 4: Gamma = [V, S, psi_1 .. psi_m]^T per frame, (n, 2 + m); m <= n_components.

    Columns in SI (m^3, m^2) and psi's own unit-free scale."""
    V = np.asarray(volume_m3, float)
    S = np.asarray(area_m2, float)
    P = np.asarray(psi, float)
    if V.ndim != 1 or S.shape != V.shape or P.ndim != 2 or len(P) != len(V):
        raise SurfaceInputError(f"eq. 4 needs V (n,), S (n,), psi (n, D) of one length; got {V.shape}, {S.shape}, {P.shape}")
    if not (1 <= m <= P.shape[1]):
        raise SurfaceInputError(f"eq. 4 m = {m}; allowed: 1..{P.shape[1]}")
    return np.column_stack([V, S, P[:, :m]])


@dataclass
class PCAResult:
    """The PCA baseline of the same occupancy vectors."""

    scores: np.ndarray
    """(n_frames, n_components) principal scores, oriented with V."""
    explained_variance_ratio: np.ndarray
    """(n_components,)"""
    fit_s: float
    varying: np.ndarray = field(repr=False)
    """(n_voxels,) bool: the voxels PCA was fitted on."""
    mean: np.ndarray = field(repr=False)
    """(n_varying,) mean occupancy of those voxels."""
    axes: np.ndarray = field(repr=False)
    """(n_components, n_varying) principal axes, oriented like the scores."""

    def transform(self, vectors: np.ndarray) -> np.ndarray:
        """(m, n_components) scores of new frames (m, n_voxels)."""
        X = _check_vectors(vectors)
        if X.shape[1] != len(self.varying):
            raise SurfaceInputError(f"frames have {X.shape[1]} voxels; this PCA was fitted on {len(self.varying)}")
        return (X[:, self.varying] - self.mean) @ self.axes.T


def fit_pca(vectors: np.ndarray, n_components: int = 10) -> PCAResult:
    """PCA of the occupancy vectors on the varying voxels (scikit-learn; randomized SVD with a
    fixed seed: deterministic and fast; timing in experiments/results/notes/surface_lle.md)."""
    from sklearn.decomposition import PCA

    t0 = time.perf_counter()
    X = _check_vectors(vectors)
    varying = X.any(axis=0) & ~X.all(axis=0)
    if not varying.any():
        raise SurfaceInputError(f"no voxel changes over the {len(X)} frames; PCA needs a moving surface")
    k = min(n_components, len(X) - 1, int(varying.sum()))
    if k < 1:
        raise SurfaceInputError(f"PCA needs at least 2 frames, got {len(X)}")
    pca = PCA(n_components=k, svd_solver="randomized", random_state=0)
    Z = pca.fit_transform(X[:, varying].astype(np.float32))
    sign = np.sign((Z - Z.mean(axis=0)).T @ (X.sum(axis=1) - X.sum(axis=1).mean()))
    sign[sign == 0] = 1.0
    return PCAResult(scores=Z * sign, explained_variance_ratio=pca.explained_variance_ratio_,
                     fit_s=time.perf_counter() - t0, varying=varying, mean=pca.mean_,
                     axes=pca.components_ * sign[:, None])


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 6: Pearson correlation of two (n,) signals (NaN where either is constant)."""
    a = np.asarray(a, float) - np.mean(a)
    b = np.asarray(b, float) - np.mean(b)
    den = np.sqrt((a @ a) * (b @ b))
    return float(a @ b / den) if den > 0 else float("nan")


def pearson_per_dimension(psi: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Table 1: (D,) Pearson coefficient of each embedding dimension with the target (n,)."""
    return np.array([pearson(psi[:, j], target) for j in range(psi.shape[1])])
