"""Table 1 of the X-ray paper (seed 001, section 3) on the twin: ten virtual patients, three
breathing patterns each, every tracker scored against the simulation's exact tumor center.

The paper's data: ten patients' 4DCT-derived DRR sequences, patients 1-5 at 256x256 and 6-10
at 512x512. Here a virtual patient is a tumor (lobe, equivalent radius, shape: spheroid or
seeded convex polytope, X-ray contrast) with its own breathing amplitude and period
(`PATIENTS`), patients 1-5 imaged at 256x256 and 6-10 at 512x512 (xray.size_px). Each has
one regular breathing pattern (Lujan, as scenes/regular.toml) and two irregular ones
(per-cycle random period and amplitude, baseline drift; `PATTERNS`), each with its own
scenario seed. Every sequence is scenes/regular.toml with these overrides, 8-bit images with
the image physics of `--physics` (default realistic: scenes/xray_realistic.toml's spectrum,
scatter, blur and detector noise; `PHYSICS_KEYS`), only the X-ray pair and `--methods`
(no Kinect, markers or surface pipeline), `--frames` pairs at the
scenario's X-ray rate (default 900, the paper's sequence length; duration_s = (frames - 1) /
rate_hz), run with twin.run.run_scenario.

The error is the paper's: the Euclidean distance between the estimated and the true 3D
tumor center (mass center of the moved tumor), in detector pixels at the isocenter (each
sequence's own pixel: pitch x sad / sdd, 1.04 mm at 256, 0.52 mm at 512) and in mm.
Frame 0 (training, the known initial position) and frames a method flags as lost are left out
of the errors; the lost share of frames 1.. is the failure rate. As a check on the loss detector
(twin.tracking.failure), `err3d_px_mean_with_lost` is the mean error over frames 1.. that have an
estimate, flagged lost or not (rules 2-4 flag a frame and track on; rule 1 leaves NaN), and the
detector is scored against the truth: `false_alarm_rate`, the share of frames within `GOOD_PX` of
the truth that are flagged lost, and `miss_rate`, the share of frames beyond `BAD_PX` (or without
an estimate) that are not. Figures are pooled over the frames of the sequences in a row
(sequences have equal length); the paper's "average" (its text: 2DR 1.05 px) is the mean of its
per-patient means, which the per-patient table gives. Total displacement: the largest distance
of the true center from its first position, px (metrics.json `xray.gt_displacement_px`),
averaged over a patient's sequences.

A polytope patient's three sequences have three different polytopes: the scenario seed draws
both the polytope and the breathing irregularity (twin.phantom.sim.Phantom).

Writes OUT/table1.csv (one row per sequence x method: the metrics.json `xray` figures and the
pooled ones) and OUT/table1.md (the paper's layout: patients x methods, mean +- std px and the
total displacement; then per method over all, 256 and 512 sequences: mean +- std px and mm,
median, p95, failure rate, ms per frame, ms to train; the CPU, the git revision and the
command; OUT/provenance.json: twin.provenance). Run folders go to OUT/runs/<frames>f/<sequence>/
(gitignored); a finished folder run from the same resolved scenario at the same clean code
revision (`cache_key`) is reused, so an interrupted table resumes, and a code change re-runs
it; a sequence that fails is recorded with its error and the others go on.

The paper's figures (`PAPER_TABLE1_PX`) are printed under the twin's, and its three findings
(`findings`) are each stated as reproduced or not.

Run: `python experiments/table1_xray.py [--frames N] [--workers K] [--patients p01,p06]
[--patterns regular,irregular_a] [--methods 2dr,3dr] [--physics realistic|mono] [--exposure-ms MS]
[--rate-hz HZ] [--out DIR]`.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from twin.config import Scenario, ScenarioError, load_scenario, scenario_to_toml
from twin.groundtruth import load_gt
from twin.provenance import git_state, provenance, revision_label

ROOT = Path(__file__).resolve().parents[1]
REGULAR = ROOT / "scenes" / "regular.toml"
REALISTIC = ROOT / "scenes" / "xray_realistic.toml"
PHYSICS_KEYS = ("photons", "noise_sigma", "kvp", "filter_mm_al", "energy_bins", "scatter", "exposure_ms",
                "detector_blur_px", "electronic_noise_quanta")
"""[xray] keys of the image physics: `--physics realistic` takes them from scenes/xray_realistic.toml
(120 kVp spectrum in 8 bins, scatter, detector blur, quantum and electronic noise, 50 ms exposure);
`--physics mono` is the monoenergetic 70 keV image with NOISE_SIGMA added (the tables before issue 14)."""
OUT = ROOT / "experiments" / "results" / "table1"
METHODS = ("2dr", "3dr", "2dr-layered", "3dr-layered", "of", "pl1", "phog", "template")
"""The paper's columns as published: 2DR, 3DR, OF, Pl1, PHOG (twin.tracking.METHODS); then this
project's layered 2DR and 3DR, and the NCC template tracker. Tables written before issue 14
(item 5) name the layered trackers 2dr and 3dr."""
BITS = 8
"""Gray levels of the images, bits (the paper's DRRs are 8-bit)."""
NOISE_SIGMA = 0.01
"""Added white Gaussian noise on the line-integral image (xray.noise_sigma; scenes/regular.toml's),
of `--physics mono`."""
PAPER_TABLE1_PX = {
    "p01": {"3dr": (0.78, 0.34), "2dr": (0.52, 0.29), "of": (2.15, 0.79), "phog": (1.63, 0.36), "pl1": (3.28, 1.30), "displacement": 8.03},
    "p02": {"3dr": (2.61, 1.62), "2dr": (2.27, 1.37), "of": (2.12, 0.90), "phog": (1.88, 0.96), "pl1": (7.54, 3.99), "displacement": 7.76},
    "p03": {"3dr": (0.83, 0.42), "2dr": (0.70, 0.38), "of": (1.10, 0.43), "phog": (2.06, 2.11), "pl1": (3.39, 0.83), "displacement": 10.47},
    "p04": {"3dr": (2.86, 1.48), "2dr": (2.67, 1.41), "of": (4.20, 1.10), "phog": (2.54, 0.84), "pl1": (4.38, 1.59), "displacement": 10.98},
    "p05": {"3dr": (1.07, 0.54), "2dr": (0.92, 0.50), "of": (2.16, 0.90), "phog": (2.14, 1.28), "pl1": (4.36, 1.19), "displacement": 5.23},
    "p06": {"3dr": (0.65, 0.54), "2dr": (0.67, 0.48), "of": (10.98, 3.40), "phog": (2.45, 1.50), "pl1": (5.76, 1.18), "displacement": 18.31},
    "p07": {"3dr": (0.99, 0.49), "2dr": (0.94, 0.45), "of": (4.80, 1.87), "phog": (4.71, 2.80), "pl1": (5.94, 1.49), "displacement": 22.13},
    "p08": {"3dr": (0.69, 0.37), "2dr": (0.72, 0.39), "of": (3.15, 1.29), "phog": (7.45, 8.30), "pl1": (5.19, 1.22), "displacement": 22.36},
    "p09": {"3dr": (0.33, 0.29), "2dr": (0.35, 0.27), "of": (1.20, 0.60), "phog": (3.07, 3.27), "pl1": (3.09, 1.01), "displacement": 7.28},
    "p10": {"3dr": (0.82, 0.46), "2dr": (0.77, 0.45), "of": (3.92, 1.80), "phog": (28.94, 11.52), "pl1": (7.16, 3.14), "displacement": 26.07},
}
"""The X-ray paper's Table 1 (seed 001, section 3): per patient, 3D error mean +- std in pixels
(patients 1-5 at 256x256, 6-10 at 512x512) and the total displacement, px. The paper's
patients are 4DCT data sets; the twin's p01..p10 share only their number and image size."""
GOOD_PX = 2.0
"""A frame within this 3D error, px, is tracked: flagging it is a false alarm of the loss detector."""
BAD_PX = 5.0
"""A frame beyond this 3D error, px, is off the tumor's centre: not flagging it is a miss."""


@dataclass(frozen=True)
class Patient:
    """A virtual patient: its tumor, its breathing amplitude and period, its detector size."""

    name: str
    lobe: str
    """tumor.lobe (twin.config.Lobe)."""
    radius_mm: float
    """tumor.radius_mm: equivalent-sphere radius, mm."""
    shape: str
    """tumor.shape: spheroid or polytope."""
    contrast: float
    """tumor.contrast: attenuation as a fraction from lung (0) to soft tissue (1)."""
    size_px: int
    """xray.size_px: detector rows = columns, px."""
    tumor_si_mm: float
    """breathing.tumor_si_mm: peak-to-peak SI motion, mm."""
    tumor_ap_mm: float
    """breathing.tumor_ap_mm: peak-to-peak AP motion, mm."""
    period_s: float
    """breathing.period_s: nominal period, s."""


PATIENTS = (
    Patient("p01", "right_lower", 12.0, "spheroid", 0.8, 256, 12.0, 4.0, 4.0),
    Patient("p02", "right_upper", 8.0, "polytope", 0.6, 256, 8.0, 3.0, 3.5),
    Patient("p03", "right_middle", 15.0, "spheroid", 0.5, 256, 10.0, 3.0, 4.5),
    Patient("p04", "left_lower", 10.0, "polytope", 0.7, 256, 16.0, 5.0, 4.0),
    Patient("p05", "left_upper", 18.0, "polytope", 0.9, 256, 6.0, 2.0, 5.0),
    Patient("p06", "right_lower", 9.0, "polytope", 0.5, 512, 15.0, 4.0, 4.0),
    Patient("p07", "right_upper", 14.0, "spheroid", 0.7, 512, 10.0, 3.0, 3.5),
    Patient("p08", "right_middle", 11.0, "polytope", 0.8, 512, 12.0, 4.0, 4.5),
    Patient("p09", "left_lower", 16.0, "spheroid", 0.6, 512, 18.0, 5.0, 4.0),
    Patient("p10", "left_upper", 7.0, "polytope", 0.9, 512, 8.0, 3.0, 5.0),
)
"""Ten patients: every lobe twice, radii 7-18 mm, spheroids and polytopes, contrasts 0.5-0.9
(fraction from lung to soft tissue), SI motion 6-18 mm peak-to-peak (the paper's mean total
displacement, 8.5 px at 256 and 19.2 px at 512, is about 9-10 mm); 1-5 at 256, 6-10 at 512."""

PATTERNS = {
    "regular": {"model": "lujan"},
    "irregular_a": {"model": "irregular", "period_cv": 0.15, "amplitude_cv": 0.15, "drift_mm_per_min": 0.0},
    "irregular_b": {"model": "irregular", "period_cv": 0.25, "amplitude_cv": 0.25, "drift_mm_per_min": 2.0},
}
"""Breathing patterns: [breathing] overrides (the regular one is scenes/regular.toml's Lujan)."""


@dataclass(frozen=True)
class Sequence:
    patient: Patient
    pattern: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.patient.name}_{self.pattern}"


def sequences(patients=PATIENTS, patterns=tuple(PATTERNS)) -> list[Sequence]:
    """Every patient x pattern, seed = 100 x patient number + the pattern's index in PATTERNS
    (a sequence is the same whichever subset is run)."""
    return [Sequence(p, pattern, 100 * (PATIENTS.index(p) + 1) + list(PATTERNS).index(pattern))
            for p in patients for pattern in patterns]


def scenario_for(seq: Sequence, frames: int, methods: tuple[str, ...] = METHODS, physics: str = "realistic",
                 exposure_ms: float | None = None, rate_hz: float | None = None) -> Scenario:
    """scenes/regular.toml with the sequence's tumor, breathing, detector and `frames` X-ray pairs;
    only the X-ray pair and `methods`; the image physics of `physics` (PHYSICS_KEYS), with
    `exposure_ms` in place of the realistic scene's and the X-ray `rate_hz` in place of
    scenes/regular.toml's (5 Hz) when given. ScenarioError on bad values."""
    if frames < 2:
        raise ScenarioError(f"frames = {frames}: need at least 2 (one to train on, one to track)")
    rate_hz = rate_hz or load_scenario(REGULAR).xray.rate_hz
    physics_keys = physics_overrides(physics, exposure_ms)
    exposure_s = 1e-3 * physics_keys.get("xray.exposure_ms", 0.0)
    # Ground truth on a grid that holds every pair's time (the exposure's middle, from exposure / 2:
    # twin.sensors.xray.frame_times), and no finer (gt.npz stays small): period gcd(1 / rate, exposure / 2).
    gt_period = Fraction(1) / Fraction(rate_hz).limit_denominator(1000)
    if exposure_s > 0:
        half = Fraction(exposure_s / 2).limit_denominator(100000)
        gt_period = Fraction(math.gcd(gt_period.numerator * half.denominator, half.numerator * gt_period.denominator),
                             gt_period.denominator * half.denominator)
    p = seq.patient
    overrides = {
        "scenario.name": seq.name, "scenario.seed": seq.seed,
        "scenario.duration_s": (frames - 1) / rate_hz + exposure_s,
        "scenario.gt_rate_hz": float(1 / gt_period),
        "tumor.lobe": p.lobe, "tumor.radius_mm": p.radius_mm, "tumor.shape": p.shape, "tumor.contrast": p.contrast,
        "breathing.tumor_si_mm": p.tumor_si_mm, "breathing.tumor_ap_mm": p.tumor_ap_mm, "breathing.period_s": p.period_s,
        **{f"breathing.{k}": v for k, v in PATTERNS[seq.pattern].items()},
        "xray.size_px": p.size_px, "xray.bits": BITS, "xray.rate_hz": rate_hz, **physics_keys,
        "tracking.methods": list(methods),
        "kinect": None, "markers": None, "surface": None,
    }
    return load_scenario(REGULAR, overrides)


def physics_overrides(physics: str, exposure_ms: float | None = None) -> dict:
    """[xray] overrides of the image physics (PHYSICS_KEYS); ScenarioError for an unknown physics."""
    if physics == "mono":
        return {"xray.noise_sigma": NOISE_SIGMA}
    if physics != "realistic":
        raise ScenarioError(f"physics = {physics!r}: allowed realistic, mono")
    xray = load_scenario(REALISTIC).xray
    overrides = {f"xray.{k}": getattr(xray, k) for k in PHYSICS_KEYS}
    if exposure_ms is not None:
        overrides["xray.exposure_ms"] = exposure_ms
    return overrides


def frame_errors_m(run_dir: Path, method: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Of a run: (errors (F,) m over the scored frames: not frame 0, not lost; errors (G,) m over
    frames 1.. with a finite estimate, lost or not; lost (T-1,) bool; errors (T-1,) m of frames
    1.., inf where there is no estimate)."""
    est = np.load(run_dir / "estimates.npz")
    gt = load_gt(run_dir / "gt.npz")
    t_s = est["xray_t_s"]
    at = np.clip(np.searchsorted(gt["t_s"], t_s - 1e-9), 0, len(gt["t_s"]) - 1)
    if not np.allclose(gt["t_s"][at], t_s, atol=1e-9, rtol=0.0):
        raise ValueError(f"{run_dir}: gt.npz has no sample at some X-ray times (gt_rate_hz must be a multiple of rate_hz)")
    lost = est[f"xray_{method}_lost"].astype(bool)
    scored = ~lost
    scored[0] = False
    err_m = np.linalg.norm(est[f"xray_{method}_center_m"] - gt["tumor_center_m"][at], axis=1)
    estimated = np.isfinite(err_m)
    estimated[0] = False
    return err_m[scored], err_m[estimated], lost[1:], np.where(np.isfinite(err_m), err_m, np.inf)[1:]


CACHE_KEY_FILE = "table1_key.json"
"""In a finished run folder: the scenario and code revision it was run with."""


def cache_key(scenario: Scenario) -> dict:
    """What a run folder must have been made from to be reused: the same resolved scenario and
    the same clean code revision (a dirty tree gives git_revision None: never reused)."""
    git = git_state()
    return {"scenario": scenario_to_toml(scenario), "git_revision": git["git_revision"] if git["git_clean"] else None}


def run_sequence(seq: Sequence, frames: int, runs_dir: Path, methods: tuple[str, ...] = METHODS,
                 physics: str = "realistic", exposure_ms: float | None = None, rate_hz: float | None = None) -> dict:
    """Run one sequence (or reuse its finished run folder); returns {"sequence", "rows" (one per
    method), "errors_px" and "errors_mm" (method -> (F,) scored-frame errors), "errors_all_px"
    (method -> errors of frames 1.. with an estimate), "lost" (method -> (T-1,) bool), "wall_s"
    (of this call), "run_wall_s" (metrics.json's), "reused", "status"}. A run that fails is a
    result with its one-line status and no rows."""
    from twin.run import run_scenario

    scenario = scenario_for(seq, frames, methods, physics, exposure_ms, rate_hz)
    out_dir = runs_dir / f"{frames}f" / seq.name
    started = time.perf_counter()
    key = cache_key(scenario)
    key_file = out_dir / CACHE_KEY_FILE
    reused = (key["git_revision"] is not None and (out_dir / "status").is_file()
              and (out_dir / "status").read_text() == "ok\n"
              and key_file.is_file() and json.loads(key_file.read_text()) == key)
    result = {"sequence": seq, "methods": tuple(methods), "rate_hz": scenario.xray.rate_hz,
              "physics": physics_overrides(physics, exposure_ms), "rows": [], "errors_px": {}, "errors_mm": {}, "errors_all_px": {}, "lost": {},
              "frame_errors_px": {}, "status": "ok"}
    if not reused:
        key_file.unlink(missing_ok=True)
        try:
            run_scenario(scenario, out_dir, rerun="none")
            key_file.write_text(json.dumps(key) + "\n")
        except Exception as error:  # noqa: BLE001 -- a failed sequence is a row, not a lost table
            result["status"] = f"error: {str(error).splitlines()[0] if str(error) else type(error).__name__}"
    result["wall_s"] = time.perf_counter() - started
    result["reused"] = reused
    if result["status"] != "ok" or not (out_dir / "metrics.json").is_file():
        result["status"] = result["status"] if result["status"] != "ok" else "error: no metrics.json"
        return result
    metrics = json.loads((out_dir / "metrics.json").read_text())
    xray = metrics["xray"]
    px_mm = xray["px_at_isocenter_mm"]
    result["run_wall_s"] = metrics["run"]["wall_s"]
    for method in methods:
        m = xray[method]
        err_m, err_all_m, lost, frame_err_m = frame_errors_m(out_dir, method)
        err_mm = err_m * 1e3
        if err_mm.size and m["err3d_mm_mean"] is not None and not np.isclose(err_mm.mean(), m["err3d_mm_mean"],
                                                                             rtol=1e-9, atol=1e-12):
            raise ValueError(f"{out_dir}: {method} errors from estimates.npz ({err_mm.mean()} mm) differ from "
                             f"metrics.json ({m['err3d_mm_mean']} mm)")
        result["errors_mm"][method], result["errors_px"][method], result["lost"][method] = err_mm, err_mm / px_mm, lost
        result["errors_all_px"][method] = err_all_m * 1e3 / px_mm
        result["frame_errors_px"][method] = frame_err_m * 1e3 / px_mm
        alarms = detector_rates(lost, frame_err_m * 1e3 / px_mm)
        p = seq.patient
        result["rows"].append({
            "sequence": seq.name, "patient": p.name, "pattern": seq.pattern, "seed": seq.seed, "size_px": p.size_px,
            "lobe": p.lobe, "radius_mm": p.radius_mm, "shape": p.shape, "contrast": p.contrast,
            "tumor_si_mm": p.tumor_si_mm, "method": method, "frames": len(lost) + 1,
            "frames_scored": m["frames_scored"], "px_at_isocenter_mm": px_mm,
            "err3d_px_mean": m["err3d_px_mean"], "err3d_px_std": m["err3d_px_std"],
            "err3d_px_median": m["err3d_px_median"],
            "err3d_px_p95": float(np.percentile(err_mm, 95) / px_mm) if err_mm.size else None,
            "err3d_mm_mean": m["err3d_mm_mean"], "err3d_mm_p95": m["err3d_mm_p95"],
            "err2d_px_mean_view0": m["err2d_px_mean"][0] if m["err2d_px_mean"] else None,
            "err2d_px_mean_view1": m["err2d_px_mean"][1] if m["err2d_px_mean"] else None,
            "err3d_px_mean_with_lost": float(err_all_m.mean() * 1e3 / px_mm) if err_all_m.size else None,
            "failure_rate": m["failure_rate"], **alarms, "ms_per_frame": m["ms_per_frame"], "ms_train": m["ms_train"],
            "gt_displacement_px": xray["gt_displacement_px"], "xray_flags": ";".join(xray.get("flags", [])),
            "error": m.get("error", ""),
        })
    return result


def detector_rates(lost: np.ndarray, err_px: np.ndarray) -> dict:
    """The loss detector against the truth, frames 1..: lost (T-1,) bool, err_px (T-1,) 3D error
    (inf: no estimate). false_alarm_rate: lost share of the frames within GOOD_PX; miss_rate:
    unflagged share of the frames beyond BAD_PX (None where there are no such frames)."""
    good, bad = err_px < GOOD_PX, err_px > BAD_PX
    return {"frames_good": int(good.sum()), "frames_bad": int(bad.sum()),
            "false_alarm_rate": float(lost[good].mean()) if good.any() else None,
            "miss_rate": float((~lost[bad]).mean()) if bad.any() else None}


def pooled(results: list[dict], method: str) -> dict:
    """One method's figures pooled over the scored frames of `results` (module docstring)."""
    ok = [r for r in results if r["status"] == "ok"]
    px = np.concatenate([r["errors_px"][method] for r in ok]) if ok else np.empty(0)
    mm = np.concatenate([r["errors_mm"][method] for r in ok]) if ok else np.empty(0)
    lost = np.concatenate([r["lost"][method] for r in ok]) if ok else np.empty(0, bool)
    with_lost = np.concatenate([r["errors_all_px"][method] for r in ok]) if ok else np.empty(0)
    frame_err = np.concatenate([r["frame_errors_px"][method] for r in ok]) if ok else np.empty(0)
    alarms = detector_rates(lost, frame_err)
    rows = [row for r in ok for row in r["rows"] if row["method"] == method]
    timed = [row["ms_per_frame"] for row in rows if row["ms_per_frame"] is not None]
    trained = [row["ms_train"] for row in rows if row["ms_train"] is not None]
    nan = float("nan")
    return {
        "sequences": len(ok), "sequences_failed": len(results) - len(ok), "frames_scored": int(px.size),
        "err3d_px_mean": float(px.mean()) if px.size else nan, "err3d_px_std": float(px.std()) if px.size else nan,
        "err3d_px_median": float(np.median(px)) if px.size else nan,
        "err3d_px_p95": float(np.percentile(px, 95)) if px.size else nan,
        "err3d_mm_mean": float(mm.mean()) if mm.size else nan, "err3d_mm_std": float(mm.std()) if mm.size else nan,
        "err3d_mm_median": float(np.median(mm)) if mm.size else nan,
        "err3d_mm_p95": float(np.percentile(mm, 95)) if mm.size else nan,
        "failure_rate": float(lost.mean()) if lost.size else nan,
        "false_alarm_rate": nan if alarms["false_alarm_rate"] is None else alarms["false_alarm_rate"],
        "miss_rate": nan if alarms["miss_rate"] is None else alarms["miss_rate"],
        "frames_good": alarms["frames_good"], "frames_bad": alarms["frames_bad"],
        "err3d_px_mean_with_lost": float(with_lost.mean()) if with_lost.size else nan,
        "ms_per_frame": float(np.mean(timed)) if timed else nan, "ms_train": float(np.mean(trained)) if trained else nan,
        "gt_displacement_px": float(np.mean([r["rows"][0]["gt_displacement_px"] for r in ok])) if ok else nan,
    }


def summary(results: list[dict]) -> dict[str, dict[str, dict]]:
    """group ("all", "256", "512") -> method -> pooled figures (a size group only when both sizes ran)."""
    groups = {"all": results, **{str(s): [r for r in results if r["sequence"].patient.size_px == s] for s in (256, 512)}}
    methods = results[0]["methods"]
    return {g: {m: pooled(rs, m) for m in methods} for g, rs in groups.items()
            if rs and (g == "all" or len(rs) < len(results))}


def _pm(mean: float, std: float, failure_rate: float = 0.0) -> str:
    """mean ± std, and the lost share when above 5 % ("—" when no frame was scored)."""
    lost = f" ({failure_rate:.0%} lost)" if failure_rate > 0.05 else ""
    return ("—" if not np.isfinite(mean) else f"{mean:.2f} ± {std:.2f}") + lost


def _alarm(rate: float, frames: int) -> str:
    """A detector rate with the number of frames it is taken over, e.g. "0.004 of 1554"."""
    return f"{_num(rate, 3)} of {frames}"


def _num(value: float, digits: int = 2) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def patient_means(results: list[dict], method: str) -> dict[str, float]:
    """patient -> mean 3D error, px, over its sequences' scored frames (the paper's per-patient cell)."""
    by_patient = {}
    for r in results:
        by_patient.setdefault(r["sequence"].patient.name, []).append(r)
    return {name: pooled(rs, method)["err3d_px_mean"] for name, rs in by_patient.items()}


def findings(results: list[dict]) -> list[str]:
    """The paper's three findings, each as measured on the twin and in the paper (PAPER_TABLE1_PX):
    (1) 2DR and 3DR beat OF, Pl1 and PHOG (average of the per-patient means, the paper's "average",
    and the number of patients where the better of 2DR/3DR beats the best baseline); (2) the 512x512
    patients have the lower pixel error (the paper: 1.63 px at 256, 0.69 at 512, mean of 2DR and 3DR;
    read also in millimetres at the isocenter: the twin's two sizes image the same panel);
    (3) 3DR is at least as robust as 2DR (failure rate and p95 over all frames; the paper gives no
    failure rate, only that both are "very robust")."""
    methods = results[0]["methods"]
    lines = []
    paper_mean = {m: float(np.mean([PAPER_TABLE1_PX[p][m][0] for p in PAPER_TABLE1_PX])) for m in ("2dr", "3dr", "of", "pl1", "phog")}
    baselines = [m for m in ("of", "pl1", "phog") if m in methods]
    for family in (("2dr", "3dr"), ("2dr-layered", "3dr-layered")):
        if not set(family) <= set(methods) or not baselines:
            continue
        ours = {m: patient_means(results, m) for m in family + tuple(baselines)}
        avg = {m: float(np.nanmean(list(v.values()))) for m, v in ours.items()}
        patients = list(ours[family[0]])
        wins = sum(min(ours[f][p] for f in family) < min(ours[b][p] for b in baselines) for p in patients)
        yes = max(avg[m] for m in family) < min(avg[b] for b in baselines)
        lines.append(f"- {' and '.join(family)} beat {', '.join(baselines)}: **{'reproduced' if yes else 'not reproduced'}**"
                     f" (average of per-patient means: " + ", ".join(f"{m} {avg[m]:.2f}" for m in avg)
                     + f" px; the better of the two beats the best baseline on {wins} of {len(patients)} patients; "
                     "paper: " + ", ".join(f"{m} {paper_mean[m]:.2f}" for m in ("2dr", "3dr") + tuple(baselines)) + " px).")
    for family in (("2dr", "3dr"), ("2dr-layered", "3dr-layered")):
        if not set(family) <= set(methods):
            continue
        by_size, pixel = {}, {}
        for size in (256, 512):
            rs = [r for r in results if r["sequence"].patient.size_px == size]
            if rs:
                by_size[size] = float(np.mean([np.nanmean(list(patient_means(rs, m).values())) for m in family]))
                pixel[size] = next((r["rows"][0]["px_at_isocenter_mm"] for r in rs if r["rows"]), np.nan)
        if len(by_size) == 2:
            yes = by_size[512] < by_size[256]
            lines.append(f"- {'/'.join(family)}: 512x512 gives the lower pixel error than 256x256: "
                         f"**{'reproduced' if yes else 'not reproduced'}** ({by_size[256]:.2f} px at 256, "
                         f"{by_size[512]:.2f} px at 512, mean of the two methods' per-patient averages; paper 1.63 and 0.69; "
                         f"in millimetres at the isocenter {by_size[256] * pixel[256]:.2f} and {by_size[512] * pixel[512]:.2f} mm, "
                         f"pixels of {pixel[256]:.3f} and {pixel[512]:.3f} mm).")
    for family in (("2dr", "3dr"), ("2dr-layered", "3dr-layered")):
        if not set(family) <= set(methods):
            continue
        f2, f3 = (pooled(results, m) for m in family)
        yes = f3["failure_rate"] <= f2["failure_rate"] and f3["err3d_px_p95"] <= f2["err3d_px_p95"]
        lines.append(f"- {family[1]} at least as robust as {family[0]}: **{'reproduced' if yes else 'not reproduced'}** "
                     f"(failure rate {f3['failure_rate']:.3f} vs {f2['failure_rate']:.3f}, p95 {f3['err3d_px_p95']:.2f} "
                     f"vs {f2['err3d_px_p95']:.2f} px).")
    return lines


def markdown(results: list[dict], frames: int, workers: int, command: str) -> str:
    """table1.md: the paper's per-patient layout, then the per-method summary (module docstring)."""
    groups = summary(results)
    methods = results[0]["methods"]
    prov = provenance()
    m = prov["machine"]
    px_mm = {r["sequence"].patient.size_px: r["rows"][0]["px_at_isocenter_mm"] for r in results if r["rows"]}
    lines = [
        "# Table 1 of the X-ray paper on the twin",
        "",
        f"{len(results)} sequences ({len({r['sequence'].patient.name for r in results})} patients x "
        f"{len({r['sequence'].pattern for r in results})} breathing patterns), {frames} X-ray pairs each "
        f"at {results[0]['rate_hz']:g} Hz, "
        f"{BITS}-bit, image physics " + ", ".join(f"{k.split('.')[1]} = {v}" for k, v in results[0]["physics"].items())
        + ". 3D error: distance between the estimated and the true tumor "
        "center, in detector pixels at the isocenter ("
        + ", ".join(f"{mm:.3f} mm at {s}x{s}" for s, mm in sorted(px_mm.items())) + ") and mm; "
        "frame 0 (training) and lost frames excluded; pooled over frames. \"Lost frames too\": the mean over "
        "frames 1.. with an estimate, flagged lost or not (a high failure rate with a small error there is the "
        f"loss detector's false alarms, not a lost tumor). False alarms: share of the frames within {GOOD_PX:g} px "
        f"of the truth flagged lost; misses: share of the frames beyond {BAD_PX:g} px (or without an estimate) "
        "not flagged (the truth scores the detector; the trackers never see it). ms per frame: mean of the "
        f"sequences' means, on {m['processor']} ({m['cpus']} cpus, {m['node']}), {workers} sequence(s) at a time.",
        "",
        f"git {revision_label(prov)}; twin {m['twin']}, python {m['python']}, "
        + ", ".join(f"{k} {v}" for k, v in prov["packages"].items() if v) + f"; `{command}`",
        "",
        "## Per patient (the paper's layout): 3D error mean ± std, px (and the share of frames lost, when > 5 %)",
        "",
        "The paper's figures (its Table 1; its patients are 4DCT data, the twin's share only their number and "
        "image size) are in the row under each patient.",
        "",
        "| patient | size | tumor | " + " | ".join(methods) + " | total displacement px |",
        "|---|---|---|" + "---|" * len(methods) + "---|",
    ]
    for patient in dict.fromkeys(r["sequence"].patient for r in results):
        rs = [r for r in results if r["sequence"].patient == patient]
        cells = [pooled(rs, method) for method in methods]
        tumor = f"{patient.lobe} {patient.shape} r{patient.radius_mm:g} mm c{patient.contrast:g}"
        failed = sum(r["status"] != "ok" for r in rs)
        lines.append(f"| {patient.name}{f' ({failed} failed)' if failed else ''} | {patient.size_px} | {tumor} | "
                     + " | ".join(_pm(c["err3d_px_mean"], c["err3d_px_std"], c["failure_rate"]) for c in cells)
                     + f" | {_num(cells[0]['gt_displacement_px'])} |")
        paper = PAPER_TABLE1_PX[patient.name]
        lines.append("| (paper) | | | " + " | ".join(f"{paper[m][0]:.2f} ± {paper[m][1]:.2f}" if m in paper else ""
                                                      for m in methods) + f" | {paper['displacement']:.2f} |")
    lines += ["", "## Per method"]
    for group, by_method in groups.items():
        title = "all sequences" if group == "all" else f"{group}x{group} sequences"
        lines += ["", f"### {title}", "",
                  "| method | error px mean ± std | error mm mean ± std | median px | p95 px | median mm | p95 mm "
                  "| failure rate | px mean, lost frames too | false alarms | misses | ms per frame | ms train "
                  "| frames scored |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for method, f in by_method.items():
            lines.append(f"| {method} | {_pm(f['err3d_px_mean'], f['err3d_px_std'])} | "
                         f"{_pm(f['err3d_mm_mean'], f['err3d_mm_std'])} | {_num(f['err3d_px_median'])} | "
                         f"{_num(f['err3d_px_p95'])} | {_num(f['err3d_mm_median'])} | {_num(f['err3d_mm_p95'])} | "
                         f"{_num(f['failure_rate'], 3)} | {_num(f['err3d_px_mean_with_lost'])} | "
                         f"{_alarm(f['false_alarm_rate'], f['frames_good'])} | "
                         f"{_alarm(f['miss_rate'], f['frames_bad'])} | "
                         f"{_num(f['ms_per_frame'], 1)} | {_num(f['ms_train'], 1)} | {f['frames_scored']} |")
        displacement_px = by_method[methods[0]]["gt_displacement_px"]
        lines.append(f"\nTotal displacement (mean over sequences): {_num(displacement_px)} px.")
    lines += ["", "## The paper's findings on the twin", ""] + findings(results)
    failed = [r for r in results if r["status"] != "ok"]
    if failed:
        lines += ["", "## Failed sequences", ""] + [f"- {r['sequence'].name}: {r['status']}" for r in failed]
    return "\n".join(lines) + "\n"


CSV_FIELDS = ("sequence", "patient", "pattern", "seed", "size_px", "lobe", "radius_mm", "shape", "contrast",
              "tumor_si_mm", "method", "status", "frames", "frames_scored", "px_at_isocenter_mm", "err3d_px_mean",
              "err3d_px_std", "err3d_px_median", "err3d_px_p95", "err3d_mm_mean", "err3d_mm_p95",
              "err2d_px_mean_view0", "err2d_px_mean_view1", "err3d_px_mean_with_lost", "failure_rate",
              "frames_good", "false_alarm_rate", "frames_bad", "miss_rate", "ms_per_frame", "ms_train",
              "gt_displacement_px", "xray_flags", "error", "wall_s")


def write_csv(results: list[dict], path: Path) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, CSV_FIELDS)
        writer.writeheader()
        for r in results:
            if r["rows"]:
                for row in r["rows"]:
                    writer.writerow({**row, "status": r["status"], "wall_s": f"{r['run_wall_s']:.1f}"})
            else:
                p = r["sequence"].patient
                writer.writerow({"sequence": r["sequence"].name, "patient": p.name, "pattern": r["sequence"].pattern,
                                 "seed": r["sequence"].seed, "size_px": p.size_px, "status": r["status"],
                                 "wall_s": f"{r['wall_s']:.1f}"})


def run_table(seqs: list[Sequence], frames: int, out: Path, workers: int = 1, runs_dir: Path | None = None,
              command: str = "", methods: tuple[str, ...] = METHODS, physics: str = "realistic",
              exposure_ms: float | None = None, rate_hz: float | None = None) -> list[dict]:
    """Run every sequence (`workers` at a time), write out/table1.csv and out/table1.md; returns the results."""
    if frames < 2:
        raise ScenarioError(f"frames = {frames}: need at least 2 (one to train on, one to track)")
    if workers < 1:
        raise ScenarioError(f"workers = {workers}: need at least 1")
    for seq in seqs:  # every scenario valid before any run starts
        scenario_for(seq, frames, methods, physics, exposure_ms, rate_hz)
    runs_dir = runs_dir or out / "runs"
    out.mkdir(parents=True, exist_ok=True)

    def report(result: dict) -> dict:
        how = "reused" if result["reused"] else f"in {result['wall_s']:.1f} s"
        print(f"{result['sequence'].name}: {result['status']} {how}", file=sys.stderr)
        return result

    if workers == 1:
        results = [report(run_sequence(seq, frames, runs_dir, methods, physics, exposure_ms, rate_hz)) for seq in seqs]
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = [pool.submit(run_sequence, seq, frames, runs_dir, methods, physics, exposure_ms, rate_hz)
                       for seq in seqs]
            results = [report(f.result()) for f in futures]
    write_csv(results, out / "table1.csv")
    (out / "table1.md").write_text(markdown(results, frames, workers, command))
    (out / "provenance.json").write_text(json.dumps(provenance(), indent=2) + "\n")
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=900, help="X-ray pairs per sequence (>= 2; the paper: ~900)")
    parser.add_argument("--workers", type=int, default=1, help="sequences run at once (processes)")
    parser.add_argument("--patients", default=",".join(p.name for p in PATIENTS), help="comma-separated, e.g. p01,p06")
    parser.add_argument("--patterns", default=",".join(PATTERNS), help="comma-separated, of: " + ", ".join(PATTERNS))
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated, of: " + ", ".join(METHODS))
    parser.add_argument("--physics", default="realistic", help="image physics: realistic (scenes/xray_realistic.toml's) or mono")
    parser.add_argument("--exposure-ms", type=float, default=None, help="exposure in place of the realistic scene's (0: none)")
    parser.add_argument("--rate-hz", type=float, default=None,
                        help="X-ray frame rate, Hz (default scenes/regular.toml's 5; the paper's videos give none)")
    parser.add_argument("--out", type=Path, default=OUT, help="folder of table1.md, table1.csv and runs/")
    args = parser.parse_args(argv)
    by_name = {p.name: p for p in PATIENTS}

    def fail(message: str) -> None:
        print(f"error: {message}", file=sys.stderr)
        raise SystemExit(2)

    patients = [by_name.get(n) for n in args.patients.split(",")]
    patterns = args.patterns.split(",")
    if None in patients:
        fail(f"--patients {args.patients!r}: allowed {', '.join(by_name)}")
    if any(p not in PATTERNS for p in patterns):
        fail(f"--patterns {args.patterns!r}: allowed {', '.join(PATTERNS)}")
    methods = tuple(args.methods.split(","))
    if any(m not in METHODS for m in methods):
        fail(f"--methods {args.methods!r}: allowed {', '.join(METHODS)}")
    command = "python experiments/table1_xray.py " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        results = run_table(sequences(patients, patterns), args.frames, args.out, args.workers, command=command.strip(),
                            methods=methods, physics=args.physics, exposure_ms=args.exposure_ms, rate_hz=args.rate_hz)
    except ScenarioError as error:
        fail(str(error))
    for group, by_method in summary(results).items():
        print(group + ": " + ", ".join(f"{m} {f['err3d_px_mean']:.2f} px" for m, f in by_method.items()), file=sys.stderr)
    print(f"wrote {args.out / 'table1.md'} and {args.out / 'table1.csv'}", file=sys.stderr)


if __name__ == "__main__":
    main()
