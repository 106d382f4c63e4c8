"""`twin cohort` (twin.cohort): reproducible draws, files that load and keep the base's sensor
tables, every patient feasible, and the drawn populations checked against the published
figures, written here independently of the module's constants."""

import csv
import math
import shutil
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from twin.cli import app
from twin.cohort import LOBE_WEIGHTS, NEAR_HEART, draw_cohort, write_cohort
from twin.config import MAX_LAG_PER_PERIOD, load_scenario, parse_scenario
from conftest import ROOT

runner = CliRunner()
BASE = ROOT / "scenes" / "regular.toml"
COMMITTED = ROOT / "scenes" / "cohort"
COMMITTED_COMMAND = ["cohort", "--n", "10", "--seed", "0", "--base", "scenes/regular.toml", "--duration", "60"]
"""How scenes/cohort/ was drawn (run from the repository root, with --out scenes/cohort --force);
its files' headers say so too. A change to twin/cohort.py or to scenes/regular.toml's tables
needs the cohort drawn again (test_committed_cohort_is_what_the_command_draws)."""

# Published figures (the sources' own numbers, not twin.cohort's constants).
HOISAK_LAG_S = (-0.65, 0.50)
"""Hoisak et al. 2004, IJROBP 60:1298: tumor-abdomen phase, -0.65 to +0.50 s."""
SEPPENWOOLDE_LOWER_FREE_SI_MM = (12.0, 2.0)
"""Seppenwoolde et al. 2002, IJROBP 53:822: lower-lobe tumors not attached to rigid structures
move 12 +- 2 mm SI (mean +- SD)."""
SEPPENWOOLDE_AP_LR_MM = (2.0, 1.0)
"""Seppenwoolde et al. 2002: AP and LR motion 2 +- 1 mm."""
SEPPENWOOLDE_HYSTERESIS_MM = (1.0, 5.0)
SEPPENWOOLDE_HYSTERESIS_SHARE = 0.5
"""Seppenwoolde et al. 2002: a 1-5 mm loop in about half of the tumors."""
SEPPENWOOLDE_CARDIAC_MM = (1.0, 4.0)
"""Seppenwoolde et al. 2002: 1-4 mm cardiac motion, mostly LR, for tumors near the heart."""
LIANG_SI_MM = (5.1, 17.3)
"""Liang et al. 2018, JACMP 19(3):94: CyberKnife liver SI amplitude range (median 11.9 mm)."""
GILL_LOWER_MINUS_UPPER_SI_MM = 8.2
"""Gill et al. 2025: lower lobes move up to 8.2 mm more SI than upper lobes."""
TOBIN_PERIOD_CV = (0.208, 0.115)
TOBIN_VOLUME_CV = (0.33, 0.149)
"""Tobin et al. 1988, J Appl Physiol 65:309: breath-to-breath CV of frequency 20.8 +- 11.5 %,
of tidal volume 33 +- 14.9 % (mean +- SD over 65 subjects)."""
TAKAO_DRIFT_SHARE = 0.7
"""Takao et al. 2016 (as cited by Ono et al. 2021): baseline drift in about 70 % of patients."""
ADULT_PERIOD_S = (3.0, 6.0)
"""Adults at rest: 10-20 breaths per minute."""

N_LARGE = 3000


@pytest.fixture(scope="module")
def large():
    return draw_cohort(N_LARGE, 12345)


def binomial_tolerance(p: float, n: int) -> float:
    """Four standard deviations of a share of n draws with probability p (a 6e-5 false alarm)."""
    return 4.0 * math.sqrt(p * (1 - p) / n)


def write(tmp_path, name="c", n=6, seed=3, **kwargs):
    out = tmp_path / name
    return out, write_cohort(n, seed, out, BASE, **kwargs)


def dotted(data, key):
    *path, last = key.split(".")
    if last in ("x", "y", "z") and len(path) == 2:
        return dotted(data, ".".join(path))["xyz".index(last)]
    for part in path:
        data = data[part]
    return data[last]


# --- files ---------------------------------------------------------------------------------

def test_same_seed_same_files_other_seed_other_patients(tmp_path):
    out_a, paths = write(tmp_path, "a", duration_s=30.0)
    out_b, _ = write(tmp_path, "b", duration_s=30.0)
    out_c, _ = write(tmp_path, "c", seed=4, duration_s=30.0)
    names = sorted(p.name for p in out_a.iterdir())
    assert names == ["cohort.csv"] + [f"patient_0{i}.toml" for i in range(1, 7)]
    for name in names:
        assert (out_a / name).read_bytes() == (out_b / name).read_bytes(), name
    assert (out_a / "cohort.csv").read_text() != (out_c / "cohort.csv").read_text()
    seeds = [load_scenario(p).scenario.seed for p in paths]
    assert len(set(seeds)) == len(seeds)
    assert len({load_scenario(p).scenario.name for p in paths}) == len(paths)


def test_every_file_loads_and_keeps_the_base_tables(tmp_path):
    out, paths = write(tmp_path, duration_s=30.0)
    base = tomllib.loads(BASE.read_text())
    for path in paths:
        scenario = load_scenario(path)
        assert scenario.breathing.model == "irregular"
        assert scenario.scenario.duration_s == 30.0
        assert scenario.scenario.gt_rate_hz == base["scenario"]["gt_rate_hz"]
        data = tomllib.loads(path.read_text())
        for table in ("markers", "kinect", "xray", "tracking", "surface"):
            assert data[table] == base[table], table
        assert data["phantom"]["resolution"] == base["phantom"]["resolution"]
        assert data["breathing"] != base["breathing"] and data["tumor"] != base["tumor"]
        assert data["phantom"]["width_mm"] != 340.0  # the default torso's: the body size is drawn


def test_header_says_where_the_patient_comes_from(tmp_path):
    _, paths = write(tmp_path, duration_s=30.0)
    text = paths[1].read_text()
    head = text[:text.index("[scenario]")].strip().splitlines()
    assert all(line.startswith("# ") for line in head)
    assert head[0] == (f"# Patient 2 of 6 of a virtual cohort drawn by `twin cohort --n 6 --seed 3 --base "
                       f"{BASE.as_posix()} --duration 30`.")
    assert "[kinect]" in text[:text.index("[scenario]")] and "unchanged" in head[3]


def test_csv_holds_every_drawn_value_as_written(tmp_path):
    out, paths = write(tmp_path, duration_s=30.0)
    with open(out / "cohort.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [row["file"] for row in rows] == [p.name for p in paths]
    for row, path in zip(rows, paths):
        data = tomllib.loads(path.read_text())
        drawn = [key for key in row if key.split(".")[0] in ("breathing", "tumor", "phantom", "scenario")]
        assert {"breathing.tumor_lag_s", "breathing.cardiac_mm.x", "tumor.lobe", "phantom.depth_mm",
                "scenario.seed"} <= set(drawn)
        for key in drawn:
            assert str(dotted(data, key)) == row[key], key
        assert 0.0 <= float(row["patient.severity"]) < 1.0
    # every drawn key of the patient tables is a column (the base's phantom material is not drawn)
    for table in ("breathing", "tumor"):
        for key, value in tomllib.loads(paths[0].read_text())[table].items():
            assert any(column.startswith(f"{table}.{key}") for column in rows[0]), key


# --- feasibility and the published ranges ------------------------------------------------

def test_every_drawn_patient_is_a_valid_scenario(large):
    """hysteresis_mm <= tumor_ap_mm, |tumor_lag_s| within the schema's share of the period, every
    range: by construction, for every one of N_LARGE patients."""
    for patient in large:
        b = patient.breathing
        assert b["hysteresis_mm"] <= b["tumor_ap_mm"]
        assert abs(b["tumor_lag_s"]) < MAX_LAG_PER_PERIOD * b["period_s"]
        parse_scenario({"breathing": b, "tumor": patient.tumor, "phantom": patient.body,
                        "scenario": {"seed": patient.seed}})


def test_lags_cover_hoisaks_range_stratified(large):
    lags = np.array([p.breathing["tumor_lag_s"] for p in large])
    assert HOISAK_LAG_S[0] <= lags.min() and lags.max() <= HOISAK_LAG_S[1]
    assert lags.max() > HOISAK_LAG_S[1] - 0.01 and lags.min() < HOISAK_LAG_S[0] + 0.01  # both ends reached
    # Stratified over the range: the count of leads is N * 0.65 / 1.15 to within one stratum,
    # and one more for the lag that rounding to the millisecond can put on zero.
    leads = (lags < 0).sum()
    expected = N_LARGE * -HOISAK_LAG_S[0] / (HOISAK_LAG_S[1] - HOISAK_LAG_S[0])
    assert abs(leads - expected) <= 2.0


def test_hysteresis_in_about_half_and_1_to_5_mm(large):
    width = np.array([p.breathing["hysteresis_mm"] for p in large])
    share = (width > 0).mean()
    assert abs(share - SEPPENWOOLDE_HYSTERESIS_SHARE) <= binomial_tolerance(SEPPENWOOLDE_HYSTERESIS_SHARE, N_LARGE)
    present = width[width > 0]
    assert SEPPENWOOLDE_HYSTERESIS_MM[0] <= present.min() and present.max() <= SEPPENWOOLDE_HYSTERESIS_MM[1]
    assert present.max() > 4.0  # the wide loops are drawn too


def test_tumor_amplitudes_by_lobe_and_attachment(large):
    def si(cls, attached):
        return np.array([p.breathing["tumor_si_mm"] for p in large
                         if p.tumor["lobe"].endswith(cls) and p.attached == attached])

    lower, upper = si("lower", False), si("upper", False)
    mean, sd = SEPPENWOOLDE_LOWER_FREE_SI_MM
    assert abs(np.median(lower) - mean) <= sd
    q1, q3 = np.percentile(lower, [25, 75])
    assert LIANG_SI_MM[0] <= q1 and q3 <= LIANG_SI_MM[1]
    assert 0.0 < np.median(lower) - np.median(upper) <= GILL_LOWER_MINUS_UPPER_SI_MM
    attached = np.concatenate([si(c, True) for c in ("lower", "middle", "upper")])
    assert np.median(attached) < np.median(upper)  # attached tumors move least
    for key in ("tumor_ap_mm", "tumor_lr_mm"):
        values = np.array([p.breathing[key] for p in large])
        assert abs(np.median(values) - SEPPENWOOLDE_AP_LR_MM[0]) <= SEPPENWOOLDE_AP_LR_MM[1], key
    lobes = [p.tumor["lobe"] for p in large]
    for lobe, weight in LOBE_WEIGHTS.items():
        assert abs(lobes.count(lobe) / N_LARGE - weight) <= binomial_tolerance(weight, N_LARGE), lobe


def test_cardiac_motion_near_the_heart_mostly_lr(large):
    near = np.array([p.breathing["cardiac_mm"] for p in large if p.tumor["lobe"] in NEAR_HEART])
    far = np.array([p.breathing["cardiac_mm"] for p in large if p.tumor["lobe"] not in NEAR_HEART])
    assert len(near) > 100 and np.all(far == 0.0)
    assert SEPPENWOOLDE_CARDIAC_MM[0] <= near[:, 0].min() and near.max() <= SEPPENWOOLDE_CARDIAC_MM[1]
    assert np.all(near[:, 0] >= near[:, 1]) and np.all(near[:, 0] >= near[:, 2])


def test_breathing_variability_and_drift_as_published(large):
    period = np.array([p.breathing["period_s"] for p in large])
    assert ADULT_PERIOD_S[0] <= period.min() and period.max() <= ADULT_PERIOD_S[1]
    # Truncation moves the means a little: within half the published SD.
    for key, (mean, sd) in (("period_cv", TOBIN_PERIOD_CV), ("amplitude_cv", TOBIN_VOLUME_CV)):
        assert abs(np.mean([p.breathing[key] for p in large]) - mean) <= sd / 2, key
    drifting = np.array([p.latent["drift"] for p in large])
    assert abs(drifting.mean() - TAKAO_DRIFT_SHARE) <= binomial_tolerance(TAKAO_DRIFT_SHARE, N_LARGE)
    common = np.array([p.breathing["drift_mm_per_min"] for p in large])
    relative = np.array([p.breathing["tumor_drift_mm_per_min"] for p in large])
    assert np.all(common[drifting] != 0.0) and np.all(common[~drifting] == 0.0)
    assert np.all(relative[~drifting] == 0.0) and np.any(relative[drifting] != 0.0, axis=1).mean() > 0.9


@pytest.mark.parametrize("seed", range(20))
def test_ten_patients_span_ideal_to_poor_surrogates(seed):
    """What the issue's acceptance asks of a 10-patient cohort, by construction: lags spanning at
    least 0.6 s, a nearly ideal patient and a strongly decorrelated one."""
    patients = draw_cohort(10, seed)
    lags = [p.breathing["tumor_lag_s"] for p in patients]
    assert max(lags) - min(lags) >= 0.6
    by_severity = sorted(patients, key=lambda p: p.severity)
    ideal, poor = by_severity[0].breathing, by_severity[-1].breathing
    assert by_severity[0].severity < 0.1 and by_severity[-1].severity > 0.9
    # Nearly ideal: a lag under 0.12 s (r ~ cos(2 pi 0.12 / 3 s) > 0.97 at the shortest breath),
    # hardly any walk, drift or own variation.
    assert abs(ideal["tumor_lag_s"]) < 0.12
    assert ideal["tumor_lag_walk_s_per_min"] <= 0.03 and ideal["tumor_amplitude_cv"] <= 0.03
    assert ideal["skin_regional_cv"] <= 0.03 and max(map(abs, ideal["tumor_drift_mm_per_min"])) <= 0.1
    # Poor: a lag over 0.38 s (r ~ cos(2 pi 0.38 / 6 s) < 0.93 at the longest breath, less at the
    # median 4 s), and at least 0.1 of walk, own amplitude and regional variation.
    assert abs(poor["tumor_lag_s"]) > 0.38
    assert poor["tumor_lag_walk_s_per_min"] >= 0.1 and poor["tumor_amplitude_cv"] >= 0.1
    assert poor["skin_regional_cv"] >= 0.1


def test_decorrelation_grows_with_severity(large):
    severity = np.array([p.severity for p in large])
    for key in ("tumor_lag_walk_s_per_min", "tumor_amplitude_cv", "skin_regional_cv", "tumor_drift_walk_mm_per_min"):
        values = np.array([p.breathing[key] for p in large])
        assert np.corrcoef(severity, values)[0, 1] > 0.8, key
    lag = np.abs([p.breathing["tumor_lag_s"] for p in large])
    assert np.corrcoef(severity, lag)[0, 1] > 0.9


@pytest.mark.slow
def test_the_tumor_fits_its_lung_in_the_tightest_patients(large):
    """build_anatomy refuses a tumor that leaves its lung: in each lobe, the two largest tumors
    for their body of N_LARGE draws fit, as a spheroid and as two random polytopes. (Without the
    lung trees: they are grown around the tumor after the fit is checked, 85 % of a build.)"""
    from twin.config import PhantomConfig, TumorConfig
    from twin.phantom.anatomy import build_anatomy

    for lobe in LOBE_WEIGHTS:
        of_lobe = [p for p in large if p.tumor["lobe"] == lobe]
        tightest = sorted(of_lobe, key=lambda p: (p.tumor["radius_mm"] + max(map(abs, p.tumor["offset_mm"])))
                          / min(p.body["width_mm"], p.body["depth_mm"]))[-2:]
        for patient in tightest:
            phantom = PhantomConfig(resolution="coarse", lung_trees=False, **patient.body)
            for shape, seed in (("spheroid", 0), ("polytope", 1), ("polytope", 2)):
                build_anatomy(phantom, TumorConfig(**{**patient.tumor, "shape": shape}), np.random.default_rng(seed))


@pytest.mark.slow
@pytest.mark.parametrize("path", sorted(COMMITTED.glob("patient_*.toml")), ids=lambda p: p.stem)
def test_committed_patient_simulates(path):
    """Each committed patient builds (the tumor fits its lung, the loop its AP motion: checks made
    when the phantom is built, not at load) and breathes: a quarter second of the phantom alone."""
    from twin.run import simulate

    scenario = load_scenario(path, {"scenario.duration_s": 0.25, "phantom.resolution": "coarse"})
    gt = simulate(scenario, sensors=False).gt.arrays()
    assert np.all(np.isfinite(gt["tumor_center_m"]))
    assert np.ptp(gt["tumor_center_m"], axis=0).max() > 0.0


# --- the committed cohort ------------------------------------------------------------------

def test_committed_cohort_is_what_the_command_draws(tmp_path, monkeypatch):
    monkeypatch.chdir(ROOT)  # the header records the base as given: scenes/regular.toml
    result = runner.invoke(app, COMMITTED_COMMAND + ["--out", str(tmp_path / "again")])
    assert result.exit_code == 0, result.output
    committed = sorted(p.name for p in COMMITTED.iterdir())
    assert committed == sorted(p.name for p in (tmp_path / "again").iterdir())
    assert len([name for name in committed if name.startswith("patient_")]) == 10
    for name in committed:
        assert (COMMITTED / name).read_bytes() == (tmp_path / "again" / name).read_bytes(), name
    for path in sorted(COMMITTED.glob("patient_*.toml")):
        assert load_scenario(path).scenario.duration_s == 60.0


# --- the command ---------------------------------------------------------------------------

def one_line_error(result, code=2):
    assert result.exit_code == code, result.output
    assert result.output.startswith("error: ") and result.output.count("\n") == 1, result.output
    return result.output


@pytest.mark.parametrize("args, says", [
    (["--n", "0"], "at least one patient"),
    (["--n", "3", "--seed", "-1"], "--seed -1"),
    (["--n", "3", "--base", "missing.toml"], "no such scenario file"),
    (["--n", "3", "--duration", "-5"], "--duration -5: scenario.duration_s = -5.0"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, says):
    result = runner.invoke(app, ["cohort", "--out", str(tmp_path / "c")] + args)
    assert says in one_line_error(result)
    assert not (tmp_path / "c").exists()


def test_a_bad_base_is_refused_with_its_key(tmp_path, write_toml):
    base = write_toml("[kinect]\nnoise = 3\n[tumor]\nlobe = 'liver'\n", name="bad.toml")
    result = runner.invoke(app, ["cohort", "--n", "2", "--base", str(base), "--out", str(tmp_path / "c")])
    assert "bad.toml" in one_line_error(result) and "--base" in result.output
    assert not (tmp_path / "c").exists()


def test_an_existing_cohort_is_kept_unless_forced(tmp_path):
    out = tmp_path / "c"
    assert runner.invoke(app, ["cohort", "--n", "3", "--out", str(out)]).exit_code == 0
    before = (out / "cohort.csv").read_text()
    result = runner.invoke(app, ["cohort", "--n", "2", "--seed", "1", "--out", str(out)])
    assert "--force" in one_line_error(result)
    assert (out / "cohort.csv").read_text() == before and (out / "patient_03.toml").exists()
    result = runner.invoke(app, ["cohort", "--n", "2", "--seed", "1", "--out", str(out), "--force"])
    assert result.exit_code == 0 and "2 patients" in result.output
    assert sorted(p.name for p in out.iterdir()) == ["cohort.csv", "patient_01.toml", "patient_02.toml"]


def test_without_a_base_only_the_patient(tmp_path):
    out = tmp_path / "c"
    assert runner.invoke(app, ["cohort", "--n", "2", "--out", str(out)]).exit_code == 0
    scenario = load_scenario(out / "patient_01.toml")
    assert scenario.kinect is None and scenario.xray is None and scenario.markers is None
    assert "No base: no sensors." in (out / "patient_01.toml").read_text()
