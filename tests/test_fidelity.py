"""The twin does what the scenario says, measured on ground truth (issue: section 5).

Tolerances from the issue: tumor SI/AP/LR peak-to-peak within 10 % of the scenario,
hysteresis loop width within 0.5 mm or 20 %, chest and abdomen skin rise within 20 %,
period as asked. Figures are per-cycle means (twin.groundtruth), so irregular scenes are
compared with their nominal amplitudes; with amplitude CV 0.15 over ~10 cycles the mean
of the cycles scatters by about 0.15 / sqrt(10) ~ 5 %, inside the 10 %.
"""

from functools import cache

import numpy as np
import pytest

from twin.config import load_scenario
from twin.scoring import motion_metrics
from twin.run import simulate
from conftest import ROOT


def _close(measured, asked, rel, abs_=0.0):
    return abs(measured - asked) <= max(rel * asked, abs_)


IN_PHASE = (("breathing.chest_lag_s", 0.0), ("breathing.chest_ratio_cv", 0.0), ("breathing.tumor_chest_share", 0.0))
"""The regular scene with chest and abdomen in phase and the tumor on the diaphragm alone."""


@cache
def _run(scene: str, seconds: float, overrides: tuple = ()):
    scenario = load_scenario(ROOT / "scenes" / f"{scene}.toml", {"scenario.duration_s": seconds, **dict(overrides)})
    ground_truth_only = scenario.model_copy(update={"kinect": None, "xray": None, "tracking": None, "surface": None})
    return scenario, simulate(ground_truth_only).gt.arrays()


@pytest.mark.slow
@pytest.mark.parametrize("scene, seconds, overrides", [("regular", 12.0, IN_PHASE), ("hysteresis", 12.0, ()),
                                                       ("irregular", 40.0, ())])
def test_fidelity(scene, seconds, overrides):
    # The regular scene's breath-to-breath partition variation (chest_ratio_cv 0.2) scatters
    # a 3-cycle mean by 0.4 x 0.2 / sqrt(3) ~ 5 % (tumor) and 12 % (chest): it is checked in
    # phase, where the amplitudes asked are exact targets.
    scenario, gt = _run(scene, seconds, overrides)
    measured = motion_metrics(gt)
    b = scenario.breathing
    for key in ("tumor_si_mm", "tumor_ap_mm", "tumor_lr_mm"):
        assert _close(measured[key], getattr(b, key), 0.10), (key, measured[key])
    assert _close(measured["hysteresis_mm"], b.hysteresis_mm, 0.20, 0.5), measured["hysteresis_mm"]
    for key in ("chest_rise_mm", "abdomen_rise_mm"):
        assert _close(measured[key], getattr(b, key), 0.20), (key, measured[key])
    # Regular breathing repeats exactly (GT sampled at 50 Hz: +-20 ms per cycle start);
    # irregular cycles scatter by period_cv / sqrt(cycles) ~ 5 %.
    period_tolerance = 0.02 / b.period_s if b.model == "lujan" else 0.10
    assert _close(measured["period_s"], b.period_s, period_tolerance), measured["period_s"]


@pytest.mark.slow
def test_chest_lag_makes_one_skin_marker_a_worse_surrogate():
    """Thoraco-abdominal asynchrony is real in the twin: with the chest in phase (regular
    scene with IN_PHASE),
    a chest marker's AP motion predicts the tumor's SI linearly; with the chest lagging by
    0.6 s of a 4 s breath (hysteresis scene) the same linear model leaves a residual of the
    order of the loop, sin(2 pi 0.6 / 4) ~ 0.8 of the SI half-amplitude at worst."""
    residual_mm = {}
    for scene in ("regular", "hysteresis"):
        _, gt = _run(scene, 12.0, IN_PHASE if scene == "regular" else ())
        marker_ap = gt["marker_centers_m"][:, 0, 2]  # xiphoid (regular), sternum (hysteresis)
        tumor_si = gt["tumor_center_m"][:, 1]
        fit = np.polyval(np.polyfit(marker_ap, tumor_si, 1), marker_ap)
        residual_mm[scene] = float(np.sqrt(np.mean((tumor_si - fit) ** 2)) * 1e3)
    assert residual_mm["regular"] < 0.3, residual_mm  # in phase: only the tissue dynamics differ
    assert residual_mm["hysteresis"] > 1.5, residual_mm
