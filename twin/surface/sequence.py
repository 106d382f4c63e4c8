"""Stages 10-13 of the surface paper composed on a voxel sequence: Algorithm 1's template box
and occupancy vectors, V and S, Algorithm 2 (LLE) and eq. 4's feature vector, the PCA baseline,
then eq. 5 fitted on the surrogate that correlates most with the target (Table 1's procedure)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from twin.surface.correlation import CorrelationEvaluation, CorrelationParams, evaluate_split
from twin.surface.features import PhysicalFeatures, physical_features
from twin.surface.lle import (LLEParams, LLEResult, PCAResult, feature_vector, fit_lle, fit_pca, pearson,
                              pearson_per_dimension)
from twin.surface.voxel import SurfaceInputError, TemplateBox, VoxelGrid, occupancy_vectors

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
