"""Calibration scoring: the Kinect plate calibration (the surface paper, eq. 1-2) and the
Kinect-NDI cross-calibration (the paper's "Comparison of Marker Position Obtained by Point
Cloud and NDI Method", Fig. 9) against the exact poses and marker centers of the model.

Failures are reported (ok false, the reason; errors NaN in Python, null in metrics.json),
never as numbers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from twin.geometry import rotation_error_deg, transform_points

if TYPE_CHECKING:
    from twin.phantom.state import PhantomState
    from twin.sensors.calibration import CameraCalibration
    from twin.sensors.cross_calibration import CrossCalibration, CrossCalibrationCapture


@dataclass(frozen=True)
class PoseError:
    rot_err_deg: float
    trans_err_mm: float
    """Distance between the estimated and the true camera center, mm."""


def pose_error(world_from_cam_est: np.ndarray, world_from_cam_true: np.ndarray) -> PoseError:
    """Error of an estimated (4, 4) world_from_cam against the true one (NaN for a failed estimate)."""
    if not np.all(np.isfinite(world_from_cam_est)):
        return PoseError(float("nan"), float("nan"))
    return PoseError(rotation_error_deg(world_from_cam_est[:3, :3], world_from_cam_true[:3, :3]),
                     float(np.linalg.norm(world_from_cam_est[:3, 3] - world_from_cam_true[:3, 3]) * 1000.0))


@dataclass(frozen=True)
class CrossCalibrationScore:
    """Errors of Kinect-derived marker centers mapped into the tracker frame, over the evaluation states."""

    err_mm: np.ndarray
    """(S, M) distance to the exact center in the tracker frame (ground truth), mm; NaN where the
    marker was not found in the cloud."""
    err_vs_tracker_mm: np.ndarray
    """(S, M) distance to the tracker's (noisy) measurement, mm (the paper's Fig. 9); NaN where either
    is missing."""
    n_missing: int
    """Marker instances not found in the cloud (reported, not silently dropped)."""

    @property
    def err_max_mm(self) -> float:
        return float(np.nanmax(self.err_mm)) if np.isfinite(self.err_mm).any() else float("nan")

    @property
    def err_rms_mm(self) -> float:
        e = self.err_mm[np.isfinite(self.err_mm)]
        return float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")


def score_cross_calibration(capture: CrossCalibrationCapture, states: Sequence[PhantomState],
                            tracker_from_world: np.ndarray) -> CrossCalibrationScore:
    """Compare the mapped cloud centers of each state (twin.sensors.marker_tracker.
    capture_cross_calibration) with the exact marker centers in the tracker frame and with the
    tracker's sample.

    Each mapped center is matched to the nearest true marker (the markers are centimeters
    apart; a second center matched to the same marker is ignored); a marker no center is
    matched to is missing (all of them when the cross-calibration failed).
    tracker_from_world: (4, 4) the tracker's true pose.
    """
    n_markers = len(states[0].marker_centers_m) if states else 0
    err = np.full((len(states), n_markers), np.nan)
    err_ndi = np.full((len(states), n_markers), np.nan)
    missing = 0
    for s, state in enumerate(states):
        truth = transform_points(tracker_from_world, state.marker_centers_m)
        sample = capture.tracker_centers_m[s]
        found = np.zeros(n_markers, bool)
        for mapped in capture.cloud_centers_tracker_m[s]:
            m = int(np.argmin(np.linalg.norm(truth - mapped, axis=1)))
            if found[m]:
                continue
            found[m] = True
            err[s, m] = np.linalg.norm(mapped - truth[m]) * 1000.0
            err_ndi[s, m] = np.linalg.norm(mapped - sample[m]) * 1000.0
        missing += int((~found).sum())
    return CrossCalibrationScore(err_mm=err, err_vs_tracker_mm=err_ndi, n_missing=missing)


def transform_error(cal: CrossCalibration, tracker_from_world: np.ndarray) -> tuple[float, float]:
    """(rotation error deg, translation error mm at the world origin) of the cross-calibration's
    (R, T) against the true (4, 4) tracker_from_world (exact only if the cloud frame were the
    true world)."""
    if not cal.ok:
        return float("nan"), float("nan")
    return (rotation_error_deg(cal.R, tracker_from_world[:3, :3]),
            float(np.linalg.norm(cal.T - tracker_from_world[:3, 3]) * 1000.0))


def calibration_metrics(calibrations: list[CameraCalibration], world_from_cam_true: np.ndarray,
                        cross: CrossCalibration | None = None, cross_score: CrossCalibrationScore | None = None,
                        tracker_from_world: np.ndarray | None = None) -> dict:
    """The metrics.json section `calibration`: per-unit plate calibration errors against
    world_from_cam_true (C, 4, 4) and, if given, the Kinect-NDI cross-calibration's
    (twin.sensors.cross_calibration.CrossCalibration and its score; tracker_from_world (4, 4) the
    tracker's true pose). Failures are reported (ok false, the reason; errors null), never as
    numbers."""

    def number(x: float) -> float | None:
        return float(x) if np.isfinite(x) else None

    errors = [pose_error(c.world_from_cam, world_from_cam_true[c.camera]) for c in calibrations]
    out = {
        "kinect_ok": [c.ok for c in calibrations],
        "kinect_rot_err_deg": [number(e.rot_err_deg) for e in errors],
        "kinect_trans_err_mm": [number(e.trans_err_mm) for e in errors],
        "kinect_reprojection_rms_px": [number(c.reprojection_rms_px) for c in calibrations],
        "kinect_failures": [c.reason for c in calibrations if not c.ok],
    }
    if cross is not None:
        rot, trans = transform_error(cross, tracker_from_world) if tracker_from_world is not None else (
            float("nan"), float("nan"))
        out.update({
            "ndi_ok": bool(cross.ok), "ndi_reason": cross.reason, "ndi_pairs": int(cross.n_pairs),
            "ndi_fit_residual_rms_mm": number(cross.residual_rms_mm),
            "ndi_transform_rot_err_deg": number(rot), "ndi_transform_trans_err_mm": number(trans),
        })
    if cross_score is not None:
        vs = cross_score.err_vs_tracker_mm
        out.update({
            "ndi_err_max_mm": number(cross_score.err_max_mm), "ndi_err_rms_mm": number(cross_score.err_rms_mm),
            "ndi_err_vs_tracker_max_mm": number(float(np.nanmax(vs))) if np.isfinite(vs).any() else None,
            "ndi_missing": int(cross_score.n_missing),
            # the paper's Fig. 9: per breathing state (rows) and marker (columns), null where unseen
            "ndi_err_mm_per_state": [[number(v) for v in row] for row in cross_score.err_mm],
            "ndi_err_vs_tracker_mm_per_state": [[number(v) for v in row] for row in vs],
        })
    return out


__all__ = ["CrossCalibrationScore", "PoseError", "calibration_metrics", "pose_error", "score_cross_calibration",
           "transform_error"]
