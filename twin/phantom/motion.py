"""The respiratory target field: where each tissue point wants to be for given drivers.

u(X, t) = a(t) phi_a(X) + c(t) phi_c(X), with X the rest position (bed frame, m), a the
abdominal-diaphragmatic driver and c the thoracic one (twin.breathing). The simulation
pulls every free tissue node toward X + u (twin.phantom.sim); elasticity resists, so
the realized motion, recorded as ground truth, is the elastic compromise.

phi_a, the abdominal-diaphragmatic compartment:
- diaphragm descent: caudal (-y) motion with a tent profile in y (0 at the pelvis, 1 at
  the diaphragm dome, 0 at the lung apex), fading near the bed (the back is pinned) and
  reduced to 20 % within 4 cm of the skin (the skin slides little over the ribs);
- abdominal bulge: anterior (+z) rise of the abdomen, a cos^2 bump in y around the
  umbilicus, growing linearly from the bed (0) to the anterior skin (1).
phi_c, the thoracic compartment: anterior rise of the chest (pump handle), a cos^2 bump
  around mid-sternum growing from the bed, and 40 % of it as lateral expansion (bucket
  handle). The 40 % is a phantom choice, in the range of the lateral/AP chest-wall
  ratios of optical surface studies (about 0.3-0.5).

Amplitudes come from the scenario: the diaphragm excursion is scaled so that the tumor
moves tumor_si_mm; the abdomen and chest bumps peak at abdomen_rise_mm and
chest_rise_mm on the anterior skin. The tumor's AP and LR motion and the loop width
(hysteresis) are then set exactly at the tumor by a local correction: a field that is 1
within 6 cm of the tumor and falls smoothly (Wendland C2) to 0 at 14 cm, carrying the
difference between the target tumor motion and the anatomical field there.

Tumor target per unit driver (s = tumor_chest_share, 0 by default): T_a = (+-lr,
-(1 - s) si', (1 - s) kappa), T_c = (0, -s si', s kappa + b). The loop width of the path
a T_a + c T_c is |b| times that of (0, -m, c), m = (1 - s) a + s c, computed on the drivers
themselves (same definition as the ground-truth metric), so b follows from hysteresis_mm;
kappa then makes the AP peak-to-peak equal tumor_ap_mm (s = 0: the old alpha = kappa, beta = b).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from twin.config import BreathingConfig, ScenarioError
from twin.groundtruth import loop_width, peak_to_peak
from twin.phantom.anatomy import Anatomy, Torso, _smoothstep

LATERAL_TO_AP = 0.4
"""Lateral (bucket-handle) chest expansion as a fraction of the anterior rise."""
PLATEAU_M, FALLOFF_M = 0.06, 0.14
"""The tumor correction is 1 within PLATEAU_M of the tumor and 0 beyond FALLOFF_M."""


@dataclass(frozen=True)
class TumorTarget:
    """Tumor displacement per unit driver, m, bed/world axes."""

    per_abdomen_m: np.ndarray
    per_chest_m: np.ndarray


def _cos2_bump(y: np.ndarray, center: float, half_width: float) -> np.ndarray:
    r = np.clip(np.abs(y - center) / half_width, 0.0, 1.0)
    return np.cos(0.5 * np.pi * r) ** 2


def _si_profile(torso: Torso, y: np.ndarray) -> np.ndarray:
    """Tent: 0 at the pelvis, 1 at the diaphragm dome, 0 at 2 cm below the apex."""
    below = (y - torso.y_bottom) / (torso.y_diaphragm - torso.y_bottom)
    above = (torso.y_top - 0.02 - y) / (torso.y_top - 0.02 - torso.y_diaphragm)
    return np.clip(np.where(y < torso.y_diaphragm, below, above), 0.0, 1.0)


def _depth_below_skin(torso: Torso, X: np.ndarray) -> np.ndarray:
    x, y, z = X.T
    return np.minimum(torso.surface_z(x, y) - z, torso.half_width(y) - np.abs(x))


def anatomical_field(torso: Torso, X: np.ndarray, diaphragm_m: float, abdomen_rise_m: float,
                     chest_rise_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(phi_a, phi_c) without the tumor correction, each (N, 3), m per unit driver."""
    x, y, z = X.T
    height = np.clip(z / torso.height(y), 0.0, 1.0)
    back = _smoothstep(z / (0.25 * torso.depth_m))
    near_skin = 0.2 + 0.8 * _smoothstep(_depth_below_skin(torso, X) / 0.04)
    phi_a = np.zeros_like(X)
    phi_a[:, 1] = -diaphragm_m * _si_profile(torso, y) * back * near_skin
    abdomen_half = 0.55 * (torso.y_diaphragm - torso.y_bottom)
    phi_a[:, 2] = abdomen_rise_m * _cos2_bump(y, torso.y_abdomen, abdomen_half) * height
    phi_c = np.zeros_like(X)
    chest = chest_rise_m * _cos2_bump(y, torso.y_chest, 0.6 * (torso.y_top - torso.y_diaphragm)) * height
    phi_c[:, 2] = chest
    phi_c[:, 0] = LATERAL_TO_AP * chest * np.clip(x / torso.half_width(y), -1.0, 1.0)
    return phi_a, phi_c


def _wendland_plateau(distance_m: np.ndarray) -> np.ndarray:
    r = np.clip((distance_m - PLATEAU_M) / (FALLOFF_M - PLATEAU_M), 0.0, 1.0)
    return (1.0 - r) ** 4 * (4.0 * r + 1.0)


def tumor_target(cfg: BreathingConfig, tumor_x_m: float, abdomen: np.ndarray, chest: np.ndarray,
                 phase: np.ndarray) -> TumorTarget:
    """Tumor motion per unit driver that gives the scenario's amplitudes and loop width,
    solved on calibration drivers (abdomen, chest, phase: (T,) over whole cycles).

    SI follows the mix m = (1 - s) a + s c (s = tumor_chest_share, 0: the diaphragm alone),
    scaled to tumor_si_mm. AP = kappa m + b c: the kappa m part is a function of SI and opens
    no loop, so the loop width is |b| times that of the path (0, -m, c), which sets b from
    hysteresis_mm; kappa then makes the AP peak-to-peak equal tumor_ap_mm."""
    si, ap, lr, h = (v / 1000.0 for v in (cfg.tumor_si_mm, cfg.tumor_ap_mm, cfg.tumor_lr_mm, cfg.hysteresis_mm))
    s = cfg.tumor_chest_share
    mix = (1.0 - s) * abdomen + s * chest
    mix_ptp = float(peak_to_peak(mix, phase)) if s > 0 else 1.0
    b = 0.0
    if h > 0.0:
        width_per_b = loop_width(np.c_[np.zeros_like(abdomen), -mix, chest], phase)
        if width_per_b < 1e-3:
            raise ScenarioError(
                f"breathing.hysteresis_mm = {cfg.hysteresis_mm}: chest_lag_s = {cfg.chest_lag_s} opens no loop "
                "in this breathing pattern; use a larger |chest_lag_s|")
        b = h / width_per_b

    def ap_error(kappa: float) -> float:
        return float(peak_to_peak(kappa * mix + b * chest, phase)) - ap

    kappa = 0.0
    if ap_error(0.0) > 1e-9:
        raise ScenarioError(
            f"breathing.hysteresis_mm = {cfg.hysteresis_mm} needs tumor_ap_mm >= "
            f"{(ap_error(0.0) + ap) * 1e3:.1f} at chest_lag_s = {cfg.chest_lag_s}; raise tumor_ap_mm")
    if ap_error(0.0) < -1e-9:
        kappa = brentq(ap_error, 0.0, 10.0 * ap + 1.0, xtol=1e-9)
    lateral = np.sign(tumor_x_m) or 1.0  # the tumor moves outward with inhalation
    return TumorTarget(per_abdomen_m=np.array([lateral * lr, -si * (1.0 - s) / mix_ptp, kappa * (1.0 - s)]),
                       per_chest_m=np.array([0.0, -si * s / mix_ptp, kappa * s + b]))


@dataclass(frozen=True)
class RespiratoryField:
    """Scenario amplitudes bound to an anatomy; evaluate at any rest points."""

    anatomy: Anatomy
    target: TumorTarget
    diaphragm_m: float
    abdomen_rise_m: float
    chest_rise_m: float

    def at(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(phi_a, phi_c) at rest points X (N, 3), bed frame, m per unit driver."""
        torso, center = self.anatomy.torso, self.anatomy.tumor_center_m
        args = (self.diaphragm_m, self.abdomen_rise_m, self.chest_rise_m)
        phi_a, phi_c = anatomical_field(torso, X, *args)
        at_a, at_c = anatomical_field(torso, center[None], *args)
        weight = _wendland_plateau(np.linalg.norm(X - center, axis=1))[:, None]
        return (phi_a + weight * (self.target.per_abdomen_m - at_a[0]),
                phi_c + weight * (self.target.per_chest_m - at_c[0]))


def respiratory_field(cfg: BreathingConfig, anatomy: Anatomy, calibration) -> RespiratoryField:
    """Bind the scenario to the anatomy; calibration = (abdomen, chest, phase) arrays."""
    torso, center = anatomy.torso, anatomy.tumor_center_m
    profile = float(_si_profile(torso, center[1:2])[0])
    if cfg.tumor_si_mm > 0 and profile < 0.05:
        raise ScenarioError("tumor: the tumor sits where the diaphragm moves nothing (lung apex); move it lower")
    target = tumor_target(cfg, float(center[0]), *calibration)
    return RespiratoryField(anatomy=anatomy, target=target,
                            diaphragm_m=cfg.tumor_si_mm / 1000.0 / max(profile, 0.05),
                            abdomen_rise_m=cfg.abdomen_rise_mm / 1000.0,
                            chest_rise_m=cfg.chest_rise_mm / 1000.0)
