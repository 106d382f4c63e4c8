"""X-ray tracking scoring (the X-ray paper's measure, section 3): the Euclidean distance
between the estimated and the true 3D tumor center (the mass center of the tumor as moved),
in mm and in pixels at the isocenter (px = detector pitch x SAD / SDD, the paper's unit);
per-view 2D errors against the projected true center. Frame 0 is the training frame (its
position is given) and is left out; frames a tracker flags as lost count in `failure_rate`,
not in the error statistics, so that a lost track is reported as failure, not as a number.
"""

from __future__ import annotations

import numpy as np


def xray_tracking_metrics(estimates: dict[str, np.ndarray], methods: list[str], truth_center_m: np.ndarray,
                          truth_uv_px: np.ndarray, px_at_iso_m: float, timing: dict[str, dict[str, float]]) -> dict:
    """metrics.json section `xray` tracking figures: per method err3d_px_mean/_std,
    err3d_mm_mean/_p95, err2d_px_mean (per view), failure_rate, ms_per_frame, ms_train; and
    gt_displacement_px (largest distance of the true center from its first position)."""
    out: dict[str, object] = {
        "px_at_isocenter_mm": px_at_iso_m * 1e3,
        "gt_displacement_px": float(np.max(np.linalg.norm(truth_center_m - truth_center_m[0], axis=1)) / px_at_iso_m),
    }
    for method in methods:
        center = estimates[f"xray_{method}_center_m"]
        uv = estimates[f"xray_{method}_uv_px"]
        lost = estimates[f"xray_{method}_lost"].astype(bool)
        scored = ~lost
        scored[0] = False
        err_m = np.linalg.norm(center - truth_center_m, axis=1)[scored]
        err2d = np.linalg.norm(uv - truth_uv_px, axis=2)[scored]
        figures: dict[str, object] = {"failure_rate": float(lost[1:].mean()) if len(lost) > 1 else 0.0,
                                      "frames_scored": int(scored.sum()), **timing[method]}
        if err_m.size:
            figures.update({
                "err3d_px_mean": float(err_m.mean() / px_at_iso_m), "err3d_px_std": float(err_m.std() / px_at_iso_m),
                "err3d_px_median": float(np.median(err_m) / px_at_iso_m),
                "err3d_mm_mean": float(err_m.mean() * 1e3), "err3d_mm_p95": float(np.percentile(err_m, 95) * 1e3),
                "err2d_px_mean": [float(v) for v in err2d.mean(axis=0)],
            })
        else:  # every frame lost: no error figure is a number
            figures.update({k: None for k in ("err3d_px_mean", "err3d_px_std", "err3d_px_median",
                                              "err3d_mm_mean", "err3d_mm_p95", "err2d_px_mean")})
        out[method] = figures
    return out
