"""Surface-pipeline scoring: the surface and marker surrogates' tumor estimates against the
true tumor center, on the frames the correlation model was not fitted on."""

from __future__ import annotations

import numpy as np


def _abs_pearson(a: np.ndarray, b: np.ndarray) -> float | None:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
        return None
    return float(abs(np.corrcoef(a[ok], b[ok])[0, 1]))


def _errors(estimate: np.ndarray, truth: np.ndarray, test: np.ndarray) -> dict[str, float | None]:
    """RMSE (mm) and MSE (mm^2) over the test frames, SI (world y) and 3D; unestimated frames
    (NaN, e.g. an occluded marker) are left out and counted."""
    e = (estimate - truth)[test]
    ok = np.isfinite(e).all(axis=1)
    if not ok.any():
        return {"rmse_mm": None, "mse_mm2": None, "rmse_3d_mm": None, "frames_unestimated": int((~ok).sum())}
    si = e[ok, 1] * 1e3
    return {"rmse_mm": float(np.sqrt(np.mean(si ** 2))), "mse_mm2": float(np.mean(si ** 2)),
            "rmse_3d_mm": float(np.sqrt(np.mean(np.sum((e[ok] * 1e3) ** 2, axis=1)))),
            "frames_unestimated": int((~ok).sum())}


def surface_metrics(estimates: dict[str, np.ndarray], gt_t_s: np.ndarray, gt_center_m: np.ndarray) -> dict:
    """metrics.json section `surface`, against the exact tumor center.

    The truth at the surface frames' times is the ground-truth log linearly interpolated
    (50 Hz log, 4 s breaths of 15 mm: interpolation error < 0.002 mm). Pearson coefficients
    are magnitudes (the papers' tables; LLE's sign is arbitrary and the tumor moves to -y on
    inhalation), with tumor SI over the whole sequence (the paper's Tables 1-2). Errors are on
    the test frames (not used for fitting): `rmse_*_mm` and `mse_*_mm2` on SI (the paper's
    Table 3 is an MSE that it labels "mm"; here it is mm^2), `rmse_*_3d_mm` in 3D."""
    t = estimates["surface_t_s"]
    truth = np.stack([np.interp(t, gt_t_s, gt_center_m[:, k]) for k in range(3)], axis=1)
    si = truth[:, 1]
    test = estimates["surface_is_test"].astype(bool)
    psi = estimates["surface_psi"]
    out: dict[str, object] = {
        "pearson_lle_dims": [_abs_pearson(psi[:, j], si) for j in range(psi.shape[1])],
        "pearson_feature": _abs_pearson(estimates["surface_surrogate"], si),
        "pearson_volume": _abs_pearson(estimates["surface_volume_m3"], si),
        "pearson_area": _abs_pearson(estimates["surface_area_m2"], si),
        "pearson_pca1": _abs_pearson(estimates["surface_pca1"], si) if "surface_pca1" in estimates else None,
    }
    variants = {"feature": "surface_tumor_center_m", "feature_single": "surface_tumor_center_single_m",
                "feature_causal": "surface_tumor_center_causal_m", "marker": "marker_tumor_center_m"}
    for name, key in variants.items():
        if key not in estimates:
            continue
        errors = _errors(estimates[key], truth, test)
        out[f"rmse_{name}_mm"] = errors["rmse_mm"]
        out[f"mse_{name}_mm2"] = errors["mse_mm2"]
        out[f"rmse_{name}_3d_mm"] = errors["rmse_3d_mm"]
        if errors["frames_unestimated"]:
            out[f"frames_unestimated_{name}"] = errors["frames_unestimated"]
    if "marker_surrogate_m" in estimates:
        out["pearson_marker"] = _abs_pearson(estimates["marker_surrogate_m"], si)
        surrogates = estimates["marker_surrogates_m"]
        out["pearson_markers"] = [_abs_pearson(surrogates[:, k], si) for k in range(surrogates.shape[1])]
        # the paper's Fig. 8: each marker's principal-motion range (its PCA on the training part)
        out["marker_principal_range_mm"] = [float(np.nanmax(c) - np.nanmin(c)) * 1e3 if np.isfinite(c).any() else None
                                            for c in surrogates.T]
    out["frames_test"] = int(test.sum())
    return out
