"""Correlation model between a breathing surrogate and the tumor (stage 13): eq. 5.

The surface paper, "Correlation Between Characterization Vector and Tumor Motion": the
breathing is divided into inhalation and exhalation "according to the amplitude of the
external motion", with "the peak and valley values of the motion as the dividing points";
each phase gets its own polynomial in the surrogate r (eq. 5, highest power N = 2 or 3):

    X_T = sum_j A+_j r^j  while inhaling,   X_T = sum_j A-_j r^j  while exhaling.

The paper's "r >= k_i / r <= k_i" is read as: k_i are the dividing points (peaks and
valleys), A+ applies from a valley to the next peak, A- from a peak to the next valley.
The model is fitted on the first part of a sequence and evaluated on the rest (the paper
split its 1-min recordings in two, `train_fraction` = 0.5).

Conventions:
- phase: int8, +1 inhalation (r rising from a valley to a peak), -1 exhalation. Surrogates
  are oriented so that they rise on inhalation (LLE's psi and V do; see lle.py); the fit
  does not depend on it, only the names of the two branches.
- target: (n,) or (n, k) tumor coordinates in the surrogate's samples, SI units (m);
  metrics in m and m^2 (the paper's Table 3 "MSE (mm)" is a mean squared error; scoring
  reports mse_*_mm2 and rmse_*_mm from these).
- Peaks and valleys offline (fit, and the paper's evaluation) are `scipy.signal.find_peaks`
  with a prominence of `min_prominence` x the surrogate's 5-95 % range, alternated; online,
  `CausalPhaseDetector` (sign of the smoothed derivative with hysteresis) sees only the past.
- Polynomials are fitted by least squares in the standardized surrogate
  (r - mean) / std of the training part: the same model as eq. 5, better conditioned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.signal import find_peaks

from twin.surface.voxel import SurfaceInputError

INHALE, EXHALE = np.int8(1), np.int8(-1)


@dataclass(frozen=True, kw_only=True)
class CorrelationParams:
    """Eq. 5's settings and the train/test split."""

    degree: int = 3
    """Highest power N of each polynomial (the paper: "preferably 2 or 3"); 3 fitted the
    phantom's LLE surrogate better than 2 (experiments/results/notes/surface_correlation.md)."""
    train_fraction: float = 0.5
    """Share of the sequence, from its start, the model is fitted on (the paper: half)."""
    min_prominence: float = 0.25
    """A peak or valley must stand out by this share of the surrogate's 5-95 % range."""
    hysteresis: float = 0.1
    """Causal detector: a turn is declared once the smoothed slope exceeds this share of its
    RMS over the training part (0.1 keeps a margin against noise; compared values in
    experiments/results/notes/surface_correlation.md)."""
    smoothing_s: float = 0.1
    """Causal detector: time constant of the exponential smoothing, s (chosen among 0.1, 0.2
    and 0.4 s: experiments/results/notes/surface_correlation.md)."""

    def __post_init__(self) -> None:
        if self.degree not in (1, 2, 3, 4, 5):
            raise SurfaceInputError(f"correlation degree = {self.degree}; allowed: 1..5 (the paper: 2 or 3)")
        if not (0.05 <= self.train_fraction <= 0.95):
            raise SurfaceInputError(f"train_fraction = {self.train_fraction}; allowed: 0.05..0.95")
        if not (0 < self.min_prominence < 1):
            raise SurfaceInputError(f"min_prominence = {self.min_prominence}; allowed: (0, 1)")
        if not (0 < self.hysteresis < 1):
            raise SurfaceInputError(f"hysteresis = {self.hysteresis}; allowed: (0, 1)")
        if not (self.smoothing_s >= 0):
            raise SurfaceInputError(f"smoothing_s = {self.smoothing_s}; allowed: >= 0 s")


# --- input checks ---------------------------------------------------------------------------

def _check_signal(r: np.ndarray, name: str) -> np.ndarray:
    x = np.asarray(r, dtype=np.float64)
    if x.ndim != 1 or len(x) == 0:
        raise SurfaceInputError(f"{name} must be a 1D signal (n,), got shape {x.shape}")
    bad = np.flatnonzero(~np.isfinite(x))
    if len(bad):
        raise SurfaceInputError(f"{name} has {len(bad)} NaN/inf samples (first at {bad[0]}); allowed: finite values only")
    return x


def _check_target(target: np.ndarray, n: int) -> tuple[np.ndarray, bool]:
    y = np.asarray(target, dtype=np.float64)
    vector = y.ndim == 1
    y = y[:, None] if vector else y
    if y.ndim != 2 or len(y) != n:
        raise SurfaceInputError(f"target must be (n,) or (n, k) with n = {n} surrogate samples, got shape {np.shape(target)}")
    bad = np.flatnonzero(~np.isfinite(y).all(axis=1))
    if len(bad):
        raise SurfaceInputError(f"target has {len(bad)} NaN/inf samples (first at {bad[0]}); allowed: finite values only")
    return y, vector


def _check_phase(phase: np.ndarray, n: int) -> np.ndarray:
    p = np.asarray(phase)
    if p.shape != (n,) or not np.all((p == 1) | (p == -1)):
        raise SurfaceInputError(f"phase must be (n = {n},) of +1 (inhale) / -1 (exhale), got shape {p.shape}")
    return p.astype(np.int8)


# --- phases ---------------------------------------------------------------------------------

def find_extrema(r: np.ndarray, min_prominence: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """Peaks and valleys of the surrogate, the dividing points k_i of eq. 5.

    r: (n,). Returns (peaks, valleys) sample indices, sorted, strictly alternating (of two
    consecutive extrema of one kind without the other between them the more extreme is
    kept). Raises when r has no breathing turn of that prominence."""
    x = _check_signal(r, "surrogate")
    lo, hi = np.percentile(x, [5, 95])
    if not hi > lo:
        raise SurfaceInputError("surrogate is constant; allowed: a breathing signal with peaks and valleys")
    prominence = min_prominence * (hi - lo)
    peaks, _ = find_peaks(x, prominence=prominence)
    valleys, _ = find_peaks(-x, prominence=prominence)
    events = sorted([(i, 1) for i in peaks] + [(i, -1) for i in valleys])
    kept: list[tuple[int, int]] = []
    for i, kind in events:
        if kept and kept[-1][1] == kind:
            j = kept[-1][0]
            if kind * x[i] > kind * x[j]:
                kept[-1] = (i, kind)
            continue
        kept.append((i, kind))
    if not kept:
        raise SurfaceInputError(
            f"surrogate has no peak or valley standing out by {min_prominence:g} of its range; "
            "allowed: a sequence of at least one breathing turn")
    peaks = np.array([i for i, k in kept if k == 1], dtype=np.int64)
    valleys = np.array([i for i, k in kept if k == -1], dtype=np.int64)
    return peaks, valleys


def split_phases(r: np.ndarray, min_prominence: float = 0.25) -> np.ndarray:
    """Offline phase split (the paper): (n,) int8, +1 from just after a valley up to and
    including the next peak (inhalation), -1 from just after a peak up to and including the
    next valley (exhalation). Before the first turn the phase is the one that ends there."""
    x = _check_signal(r, "surrogate")
    peaks, valleys = find_extrema(x, min_prominence)
    turns = np.sort(np.concatenate([peaks, valleys]))
    ends_inhale = np.isin(turns, peaks)  # a peak ends an inhalation
    phase = np.empty(len(x), np.int8)
    start = 0
    for t, is_peak in zip(turns, ends_inhale):
        phase[start:t + 1] = INHALE if is_peak else EXHALE
        start = t + 1
    phase[start:] = EXHALE if ends_inhale[-1] else INHALE
    return phase


class CausalPhaseDetector:
    """Real-time phase: the sign of the smoothed surrogate's derivative, with hysteresis.

    The surrogate is smoothed by an exponential moving average (weight `alpha` of the new
    sample); its change per sample d is the smoothed derivative. The phase turns to
    exhalation when d < -threshold and back to inhalation when d > +threshold, so that
    noise within +-threshold never flips it. Each update uses only the samples so far; a
    turn is reported once the slope past the turn exceeds the threshold (plus the
    smoothing lag). Before the first decision the phase is inhalation.
    """

    def __init__(self, threshold: float, alpha: float = 1.0):
        if not (threshold > 0 and np.isfinite(threshold)):
            raise SurfaceInputError(f"phase detector threshold = {threshold}; allowed: > 0 surrogate units per sample")
        if not (0 < alpha <= 1):
            raise SurfaceInputError(f"phase detector alpha = {alpha}; allowed: (0, 1]")
        self.threshold = float(threshold)
        self.alpha = float(alpha)
        self.smoothed: float | None = None
        self.phase = INHALE

    def update(self, r: float) -> np.int8:
        """Feed one sample, get the phase at that sample."""
        if not np.isfinite(r):
            raise SurfaceInputError(f"phase detector got a non-finite surrogate sample {r}; allowed: finite values")
        if self.smoothed is None:
            self.smoothed = float(r)
            return self.phase
        d = self.alpha * (float(r) - self.smoothed)
        self.smoothed += d
        if self.phase == INHALE and d < -self.threshold:
            self.phase = EXHALE
        elif self.phase == EXHALE and d > self.threshold:
            self.phase = INHALE
        return self.phase


def smoothing_alpha(smoothing_s: float, sample_rate_hz: float) -> float:
    """EMA weight of the new sample for a time constant smoothing_s at sample_rate_hz (1: none)."""
    return 1.0 if smoothing_s == 0 else float(1.0 - np.exp(-1.0 / (smoothing_s * sample_rate_hz)))


def slope_rms(r: np.ndarray, alpha: float) -> float:
    """RMS change per sample of the EMA-smoothed surrogate (the detector's scale)."""
    x = _check_signal(r, "surrogate")
    s = np.empty_like(x)
    s[0] = x[0]
    for i in range(1, len(x)):
        s[i] = s[i - 1] + alpha * (x[i] - s[i - 1])
    return float(np.sqrt(np.mean(np.diff(s) ** 2))) if len(x) > 1 else 0.0


def causal_phases(r: np.ndarray, threshold: float, alpha: float = 1.0) -> np.ndarray:
    """(n,) int8 phases of `CausalPhaseDetector` run over r in order."""
    x = _check_signal(r, "surrogate")
    det = CausalPhaseDetector(threshold, alpha)
    return np.array([det.update(v) for v in x], dtype=np.int8)


# --- eq. 5 ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Polynomial:
    """X_T = sum_j A_j z^j with z = (r - center) / scale; coef (N + 1, k), lowest power first."""

    coef: np.ndarray
    center: float
    scale: float

    def predict(self, r: np.ndarray) -> np.ndarray:
        """(n, k) for r (n,)."""
        z = (np.asarray(r, float) - self.center) / self.scale
        return np.vander(z, len(self.coef), increasing=True) @ self.coef


def _standardization(r: np.ndarray) -> tuple[float, float]:
    sd = float(np.std(r))
    return float(np.mean(r)), sd if sd > 0 else 1.0


def _fit(r: np.ndarray, y: np.ndarray, degree: int, center: float, scale: float, what: str) -> Polynomial:
    if len(r) < degree + 1:
        raise SurfaceInputError(f"{what} has {len(r)} samples; a degree-{degree} polynomial needs at least {degree + 1}")
    z = (r - center) / scale
    A = np.vander(z, degree + 1, increasing=True)
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    return Polynomial(coef=coef, center=center, scale=scale)


@dataclass(frozen=True)
class SinglePolynomialModel:
    """The comparison: one polynomial for the whole breath (no phases)."""

    poly: Polynomial
    vector: bool

    def predict(self, r: np.ndarray, phase: np.ndarray | None = None) -> np.ndarray:
        y = self.poly.predict(_check_signal(r, "surrogate"))
        return y[:, 0] if self.vector else y


@dataclass(frozen=True)
class TwoPhaseModel:
    """Eq. 5: A+ for inhalation, A- for exhalation."""

    inhale: Polynomial
    exhale: Polynomial
    vector: bool

    def predict(self, r: np.ndarray, phase: np.ndarray) -> np.ndarray:
        x = _check_signal(r, "surrogate")
        p = _check_phase(phase, len(x))
        y = np.where((p == INHALE)[:, None], self.inhale.predict(x), self.exhale.predict(x))
        return y[:, 0] if self.vector else y


def fit_single(r: np.ndarray, target: np.ndarray, degree: int = 2) -> SinglePolynomialModel:
    """One least-squares polynomial of the surrogate r (n,) to target (n,) or (n, k)."""
    x = _check_signal(r, "surrogate")
    y, vector = _check_target(target, len(x))
    c, s = _standardization(x)
    return SinglePolynomialModel(poly=_fit(x, y, degree, c, s, "training sequence"), vector=vector)


def fit_two_phase(r: np.ndarray, target: np.ndarray, phase: np.ndarray, degree: int = 2) -> TwoPhaseModel:
    """Eq. 5 of the surface paper: separate least-squares polynomials of degree N for the
    inhalation (+1) and exhalation (-1) samples of r (n,), target (n,) or (n, k), phase (n,)."""
    x = _check_signal(r, "surrogate")
    y, vector = _check_target(target, len(x))
    p = _check_phase(phase, len(x))
    c, s = _standardization(x)
    up, down = p == INHALE, p == EXHALE
    return TwoPhaseModel(inhale=_fit(x[up], y[up], degree, c, s, "inhalation part of the training sequence"),
                         exhale=_fit(x[down], y[down], degree, c, s, "exhalation part of the training sequence"),
                         vector=vector)


# --- fit on the first part, evaluate on the rest --------------------------------------------

def rmse(prediction: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Root mean squared error per column (scalar for (n,) inputs), in the inputs' unit, over
    the samples that have a prediction (NaN predictions are failures, counted apart)."""
    e = np.asarray(prediction, float) - np.asarray(truth, float)
    e = e.reshape(len(e), -1)
    ok = np.isfinite(e).all(axis=1)
    if not ok.any():
        out = np.full(e.shape[1], np.nan)
    else:
        out = np.sqrt(np.mean(e[ok] ** 2, axis=0))
    return out[0] if np.ndim(prediction) == 1 else out


@dataclass
class CorrelationEvaluation:
    """Eq. 5 and the single polynomial, fitted on samples [0, n_train), evaluated on the rest."""

    n_train: int
    two_phase: TwoPhaseModel
    single: SinglePolynomialModel
    phase_offline: np.ndarray
    """(n,) int8 peaks/valleys split, train and test parts each split on its own (the paper)."""
    phase_causal: np.ndarray
    """(n,) int8 real-time detector run from the start (threshold from the training part)."""
    prediction: np.ndarray
    """(n_test,) or (n_test, k): eq. 5 on the test part with offline phases (the paper's)."""
    prediction_causal: np.ndarray
    """eq. 5 with the causal detector's phases."""
    prediction_single: np.ndarray
    """the single polynomial."""
    truth: np.ndarray
    """the target on the test part."""

    @property
    def n_failed(self) -> int:
        """Test samples without a prediction (NaN)."""
        p = np.asarray(self.prediction, float).reshape(len(self.prediction), -1)
        return int(np.count_nonzero(~np.isfinite(p).all(axis=1)))

    def rmse(self, which: Literal["two_phase", "causal", "single"] = "two_phase") -> np.ndarray:
        pred = {"two_phase": self.prediction, "causal": self.prediction_causal, "single": self.prediction_single}[which]
        return rmse(pred, self.truth)

    def mse(self, which: Literal["two_phase", "causal", "single"] = "two_phase") -> np.ndarray:
        return self.rmse(which) ** 2


def evaluate_split(r: np.ndarray, target: np.ndarray, params: CorrelationParams = CorrelationParams(), *,
                   sample_rate_hz: float, valid: np.ndarray | None = None) -> CorrelationEvaluation:
    """Fit eq. 5 (and the single polynomial) on the first `train_fraction` of the samples, and
    predict the rest.

    r: (n,) surrogate; target: (n,) or (n, k) tumor position at the same samples, m;
    sample_rate_hz: the surrogate's rate (for the causal detector's smoothing). The test
    part's phases come from its own peaks and valleys, as the paper evaluated offline; the
    causal detector's are given beside them. valid: (n,) bool, training samples to fit on
    (default all; the marker baseline leaves out samples where the marker was unseen).
    Only the training part of the target is read for the fit: a pipeline passes its planning
    labels there and NaN after (then `truth` is NaN and scoring compares the predictions
    with the ground truth itself)."""
    x = _check_signal(r, "surrogate")
    if not (sample_rate_hz > 0 and np.isfinite(sample_rate_hz)):
        raise SurfaceInputError(f"sample_rate_hz = {sample_rate_hz}; allowed: > 0")
    n = len(x)
    n_train = round(params.train_fraction * n)
    if n_train < 2 * (params.degree + 1) or n - n_train < 2:
        raise SurfaceInputError(
            f"sequence of {n} samples is too short to fit degree {params.degree} on {params.train_fraction:g} of it and test on the rest")
    if np.shape(target)[:1] != (n,):
        raise SurfaceInputError(f"target must be (n,) or (n, k) with n = {n} surrogate samples, got shape {np.shape(target)}")
    _check_target(np.asarray(target)[:n_train], n_train)
    target = np.asarray(target, float)
    train, test = slice(0, n_train), slice(n_train, n)
    phase_train = split_phases(x[train], params.min_prominence)
    phase_test = split_phases(x[test], params.min_prominence)
    use = np.ones(n_train, bool) if valid is None else np.asarray(valid, bool)[:n_train]
    two = fit_two_phase(x[train][use], target[train][use], phase_train[use], params.degree)
    single = fit_single(x[train][use], target[train][use], params.degree)
    alpha = smoothing_alpha(params.smoothing_s, sample_rate_hz)
    threshold = params.hysteresis * slope_rms(x[train], alpha)
    if not threshold > 0:
        raise SurfaceInputError("surrogate is constant over the training part; allowed: a breathing signal")
    phase_causal = causal_phases(x, threshold, alpha)
    return CorrelationEvaluation(
        n_train=n_train, two_phase=two, single=single,
        phase_offline=np.concatenate([phase_train, phase_test]), phase_causal=phase_causal,
        prediction=two.predict(x[test], phase_test),
        prediction_causal=two.predict(x[test], phase_causal[test]),
        prediction_single=single.predict(x[test]),
        truth=target[test])
