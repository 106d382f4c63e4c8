"""The surface-voxel surrogate of the surface paper (seed 000), stages 1-14.

Stages (one module each, each function names its equation, algorithm or figure):

- `cloud`: 1. approximate synchronization and fusion with the calibrated extrinsics (eq.
  1-2); 2. bilateral filter and statistical outlier removal; 3. ICP (eq. 3); 4. distance and
  color segmentation; 5. moving least squares.
- `watertight`: 6. boundary points (angle criterion) split into shoulder, waist and
  abdominal end; 7. the watertight model (Fig. 3-4); 8. Poisson reconstruction.
- `voxel`: 9. solid voxelization at 5 mm (`voxelize_mesh`); 10. Algorithm 1, the template
  bounding box and the frames' binary occupancy vectors (`occupancy_vectors`). The one
  statement of how voxel indices map to world axes is voxel.py's docstring.
- `heightfield`: the fast path, stages 5-9 replaced by a height field over the couch.
- `features`: 11. volume V and surface area S of the voxel model, and of the mesh.
- `lle`: 12. Algorithm 2 (LLE, d from the eigenvalue contribution), eq. 4's Gamma, the PCA baseline.
- `correlation`: 13. eq. 5, two polynomials split at the surrogate's peaks and valleys, the
  single-polynomial comparison, the causal phase detector, fit-on-first-part evaluation.
- `marker`: 14. the same model driven by one marker's principal motion (Tables 2-3, Fig. 8).
- `pipeline`: the composition: `SurfaceFrontEnd` (stages 1-9 online, frame by frame, fast
  or faithful) and `estimate_tumor` (stages 10-14 on the sequence, with planning labels).

From a notebook::

    grids = [voxelize_mesh(m.vertices_m, m.faces) for m in meshes]
    feats = surface_features(grids)                      # Alg. 1, V, S, Alg. 2, eq. 4
    corr = surface_correlation(feats, tumor_si_m, sample_rate_hz=30.0)
    corr.pearson_dims, corr.evaluation.rmse(), corr.evaluation.rmse("single")

or from saved Kinect frames, see `pipeline.frames_from_obs`.

Errors: bad input raises `SurfaceInputError` (a ValueError), one line.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from twin.surface.correlation import (
    CausalPhaseDetector,
    CorrelationEvaluation,
    CorrelationParams,
    TwoPhaseModel,
    causal_phases,
    evaluate_split,
    find_extrema,
    fit_single,
    fit_two_phase,
    rmse,
    split_phases,
)
from twin.surface.features import (
    PhysicalFeatures,
    mesh_area_m2,
    mesh_volume_m3,
    physical_features,
    voxel_area_m2,
    voxel_volume_m3,
)
from twin.surface.lle import (
    LLEParams,
    LLEResult,
    PCAResult,
    feature_vector,
    fit_lle,
    fit_pca,
    pearson,
    pearson_per_dimension,
)
from twin.surface.marker import (
    MarkerBaseline,
    MarkerPCA,
    marker_baseline,
    marker_pca,
    principal_motion_range_m,
)
from twin.surface.voxel import (
    VOXEL_M,
    SurfaceInputError,
    TemplateBox,
    VoxelGrid,
    occupancy_vectors,
    template_box,
    voxelize_mesh,
)

__all__ = [
    "VOXEL_M", "CausalPhaseDetector", "CorrelationEvaluation", "CorrelationParams", "LLEParams", "LLEResult",
    "MarkerBaseline", "MarkerPCA", "PCAResult", "PhysicalFeatures", "SurfaceCorrelation",
    "SurfaceFeatures", "SurfaceInputError", "SurfaceParams", "TemplateBox", "TwoPhaseModel", "VoxelGrid", "best_dimension",
    "causal_phases", "evaluate_split", "feature_vector", "find_extrema", "fit_lle", "fit_pca", "fit_single",
    "fit_two_phase", "marker_baseline", "marker_pca", "mesh_area_m2", "mesh_volume_m3", "occupancy_vectors",
    "pearson", "pearson_per_dimension", "physical_features", "principal_motion_range_m", "rmse",
    "split_phases", "surface_correlation", "surface_features", "template_box", "voxel_area_m2",
    "voxel_volume_m3", "voxelize_mesh",
]

LLEFit = Literal["sequence", "train"]


@dataclass(frozen=True, kw_only=True)
class SurfaceParams:
    """Settings of stages 10-13 (voxelization's size and backend are `voxelize_mesh`'s arguments)."""

    lle: LLEParams = field(default_factory=LLEParams)
    correlation: CorrelationParams = field(default_factory=CorrelationParams)
    lle_fit: LLEFit = "sequence"
    """"sequence": LLE on every frame (the paper: the embedding is unsupervised, computed on
    the whole recording before the split); "train": on the training part only, the rest
    mapped in by `LLEResult.transform` (what a real-time system could do)."""
    n_pca: int = 10
    """Principal components of the PCA baseline."""

    @classmethod
    def from_config(cls, cfg) -> SurfaceParams:
        """Stages 10-13 settings from the scenario's [surface] table (twin.config.SurfaceConfig)."""
        return cls(
            lle=LLEParams(n_neighbors=cfg.n_neighbors, n_components=cfg.n_components,
                          contribution=cfg.contribution, tie_break=cfg.tie_break),
            correlation=CorrelationParams(degree=cfg.degree, train_fraction=cfg.train_fraction),
            lle_fit=cfg.lle_fit)


@dataclass
class SurfaceFeatures:
    """Stages 10-12 for one sequence."""

    box: TemplateBox
    """Algorithm 1's template box."""
    physical: PhysicalFeatures
    """V and S per frame."""
    lle: LLEResult
    """Algorithm 2 (fitted on `n_fit` frames)."""
    psi: np.ndarray
    """(n, n_components) LLE coordinates of every frame."""
    gamma: np.ndarray
    """(n, 2 + d) eq. 4: [V, S, psi_1 .. psi_d]."""
    pca: PCAResult
    """The PCA baseline (fitted on the same frames as LLE)."""
    pca_scores: np.ndarray
    """(n, n_pca) PCA scores of every frame."""
    n_fit: int
    """Frames the embeddings were fitted on (from the start)."""
    s_lle_fit: float = float("nan")
    """Wall time of Algorithm 2's fit, s."""


def surface_features(grids: list[VoxelGrid], params: SurfaceParams = SurfaceParams()) -> SurfaceFeatures:
    """Stages 10-12: Algorithm 1, V and S, Algorithm 2 and eq. 4 (and the PCA baseline) on
    the frames' voxel grids, in time order."""
    box, vectors = occupancy_vectors(grids)
    physical = physical_features(vectors, box)
    n = len(vectors)
    n_fit = n if params.lle_fit == "sequence" else round(params.correlation.train_fraction * n)
    started = time.perf_counter()
    lle = fit_lle(vectors[:n_fit], params.lle)
    s_lle_fit = time.perf_counter() - started
    psi = lle.psi if n_fit == n else np.vstack([lle.psi, lle.transform(vectors[n_fit:])])
    pca = fit_pca(vectors[:n_fit], params.n_pca)
    scores = pca.scores
    if n_fit < n:
        scores = np.vstack([scores, pca.transform(vectors[n_fit:])])
    gamma = feature_vector(physical.volume_m3, physical.area_m2, psi, lle.d)
    return SurfaceFeatures(box=box, physical=physical, lle=lle, psi=psi, gamma=gamma, pca=pca,
                           pca_scores=scores, n_fit=n_fit, s_lle_fit=s_lle_fit)


@dataclass
class SurfaceCorrelation:
    """Stage 13 for the voxel feature: the chosen surrogate and eq. 5 fitted and tested on it."""

    dimension: int
    """Index j (0-based) of the LLE dimension psi_{j+1} used as eq. 5's r."""
    surrogate: np.ndarray
    """(n,) r = psi_{j+1}."""
    pearson_dims: np.ndarray
    """(n_components,) Table 1: Pearson of each psi with the target over the whole sequence."""
    pearson_volume: float
    pearson_area: float
    evaluation: CorrelationEvaluation


def best_dimension(features: SurfaceFeatures, target_train: np.ndarray) -> int:
    """Index j (0-based) of the psi among psi_1 .. psi_d that correlates most (|Pearson|) with
    the target over the training frames (the first len(target_train)): the paper's Table 1
    procedure, which found one dimension above 0.9 and kept it."""
    n_train = len(target_train)
    return int(np.nanargmax([abs(pearson(features.psi[:n_train, j], target_train)) for j in range(features.lle.d)]))


def surface_correlation(features: SurfaceFeatures, target: np.ndarray, *, sample_rate_hz: float,
                        params: SurfaceParams = SurfaceParams()) -> SurfaceCorrelation:
    """Stage 13 on the voxel feature: r is the psi among psi_1 .. psi_d that correlates most
    with the target on the training part (the paper's Table 1 procedure, which found one
    dimension above 0.9 and kept it), then eq. 5 is fitted on the first part and tested.

    target: (n,) tumor coordinate (e.g. SI, world y) at the frames' times, m."""
    y = np.asarray(target, float)
    if y.ndim != 1 or len(y) != len(features.psi):
        raise SurfaceInputError(f"target must be (n = {len(features.psi)},) at the frames' times, got shape {y.shape}")
    j = best_dimension(features, y[:round(params.correlation.train_fraction * len(y))])
    r = features.psi[:, j]
    return SurfaceCorrelation(
        dimension=j, surrogate=r, pearson_dims=pearson_per_dimension(features.psi, y),
        pearson_volume=pearson(features.physical.volume_m3, y), pearson_area=pearson(features.physical.area_m2, y),
        evaluation=evaluate_split(r, y, params.correlation, sample_rate_hz=sample_rate_hz))
