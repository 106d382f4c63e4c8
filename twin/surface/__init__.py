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
- `sequence`: stages 10-13 composed on a sequence (`surface_features`, `surface_correlation`).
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

from twin.lazy import lazy_names

_WHERE = {
    "CausalPhaseDetector": "correlation",
    "CorrelationEvaluation": "correlation",
    "CorrelationParams": "correlation",
    "LLEFit": "sequence",
    "LLEParams": "lle",
    "LLEResult": "lle",
    "MarkerBaseline": "marker",
    "MarkerPCA": "marker",
    "PCAResult": "lle",
    "PhysicalFeatures": "features",
    "SurfaceCorrelation": "sequence",
    "SurfaceFeatures": "sequence",
    "SurfaceInputError": "voxel",
    "SurfaceParams": "sequence",
    "TemplateBox": "voxel",
    "TwoPhaseModel": "correlation",
    "VOXEL_M": "voxel",
    "VoxelGrid": "voxel",
    "best_dimension": "sequence",
    "causal_phases": "correlation",
    "evaluate_split": "correlation",
    "feature_vector": "lle",
    "find_extrema": "correlation",
    "fit_lle": "lle",
    "fit_pca": "lle",
    "fit_single": "correlation",
    "fit_two_phase": "correlation",
    "marker_baseline": "marker",
    "marker_pca": "marker",
    "mesh_area_m2": "features",
    "mesh_volume_m3": "features",
    "occupancy_vectors": "voxel",
    "pearson": "lle",
    "pearson_per_dimension": "lle",
    "physical_features": "features",
    "principal_motion_range_m": "marker",
    "rmse": "correlation",
    "split_phases": "correlation",
    "surface_correlation": "sequence",
    "surface_features": "sequence",
    "template_box": "voxel",
    "voxel_area_m2": "features",
    "voxel_volume_m3": "features",
    "voxelize_mesh": "voxel",
}
"""Each public name's module. Loaded on first use (PEP 562): the front end's child process
(twin.run.consumer_process), which needs stages 1-9 only, does not import stages 10-14's
scipy.signal and scikit-learn (~1 CPU-s)."""

__all__ = sorted(_WHERE)

__getattr__, __dir__ = lazy_names(__name__, _WHERE, globals())
