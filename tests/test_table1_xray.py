"""experiments/table1_xray.py (the X-ray paper's Table 1, section 3, on the twin): its code path
on two short 256x256 sequences of patient p01, with real runs (twin.run.run_scenario)."""

import csv
import importlib.util
import sys

import numpy as np
import pytest

from conftest import ROOT
from twin.groundtruth import load_gt

spec = importlib.util.spec_from_file_location("table1_xray", ROOT / "experiments" / "table1_xray.py")
table1 = importlib.util.module_from_spec(spec)
sys.modules["table1_xray"] = table1  # dataclasses look their module up by name
spec.loader.exec_module(table1)

FRAMES = 16
"""3 s at 5 Hz: from end-exhale through end-inhale (at 2 s for p01's 4 s period) and back part way."""

BOUND_PX = 2.0
"""Largest mean 3D error allowed to the layered 2DR and 3DR, px at the isocenter (2.08 mm at 256x256). The
geometry is exact on the twin (the trackers back-project through the same P as the truth), so
what is left is the regression's own error: the paper measured 1.63 px on average at 256x256.
A tracker that stood still would score the mean displacement, checked below to be over twice
this bound on these frames, so the bound tells tracking from not tracking."""


@pytest.fixture(scope="module")
def table(tmp_path_factory):
    out = tmp_path_factory.mktemp("table1")
    p01 = table1.PATIENTS[0]
    assert p01.size_px == 256
    seqs = table1.sequences([p01], ["regular", "irregular_b"])
    return out, seqs, table1.run_table(seqs, FRAMES, out)


def test_every_sequence_and_method_has_a_row(table):
    out, seqs, results = table
    assert [r["status"] for r in results] == ["ok", "ok"]
    with (out / "table1.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert sorted((r["sequence"], r["method"]) for r in rows) == sorted(
        (s.name, m) for s in seqs for m in table1.METHODS)
    assert all(int(r["frames"]) == FRAMES for r in rows)
    md = (out / "table1.md").read_text()
    per_method = md.split("## Per method")[1]
    for method in table1.METHODS:
        assert per_method.count(f"\n| {method} | ") == 1, method
    assert "| false alarms | misses |" in per_method
    assert "\n| p01 | 256 | " in md.split("## Per method")[0]  # the paper's per-patient row
    assert "1.042 mm at 256x256" in md  # the pixel size at the isocenter is stated
    # The paper's own p01 row under the twin's, in the same columns (2dr, 3dr first; seed 001 Table 1).
    assert "\n| (paper) | | | 0.52 ± 0.29 | 0.78 ± 0.34 | " in md
    found = md.split("## The paper's findings on the twin")[1]
    for claim in ("2dr and 3dr beat of, pl1, phog", "3dr at least as robust as 2dr"):
        assert found.count(f"- {claim}: **") == 1, claim


def test_regression_trackers_are_finite_and_within_the_bound(table):
    out, seqs, results = table
    figures = table1.summary(results)["all"]
    standing_still_px = []
    for seq in seqs:
        gt = load_gt(out / "runs" / f"{FRAMES}f" / seq.name / "gt.npz")
        px_mm = results[0]["rows"][0]["px_at_isocenter_mm"]
        standing_still_px.append(np.linalg.norm(gt["tumor_center_m"][1:] - gt["tumor_center_m"][0], axis=1) * 1e3 / px_mm)
    assert np.mean(np.concatenate(standing_still_px)) > 2 * BOUND_PX
    for method in ("2dr", "3dr"):  # as published: every figure a number (the paper's training reads the ribs)
        f = figures[method]
        assert f["frames_scored"] > 0 and all(np.isfinite(f[k]) for k in ("err3d_px_mean", "ms_per_frame",
                                                                          "ms_train")), (method, f)
    for method in ("2dr-layered", "3dr-layered"):
        f = figures[method]
        # Most frames are scored (not flagged lost), and every figure is a number.
        assert f["frames_scored"] >= 0.8 * 2 * (FRAMES - 1), (method, f)
        assert all(np.isfinite(f[k]) for k in ("err3d_px_mean", "err3d_px_std", "err3d_px_median", "err3d_px_p95",
                                               "err3d_mm_mean", "ms_per_frame", "ms_train")), (method, f)
        assert f["err3d_px_mean"] < BOUND_PX, (method, f)
        # The loss detector flags at most one of the frames tracked within 2 px (it flagged 30-36 %
        # of them on the short table before issue 6; twin/tracking/failure.py).
        assert f["frames_good"] > 0 and f["false_alarm_rate"] * f["frames_good"] <= 1.0, (method, f)
        assert f["err3d_mm_mean"] == pytest.approx(f["err3d_px_mean"] * 1.0416667, rel=1e-6)


def test_bad_frames_is_one_line_error(capsys):
    with pytest.raises(SystemExit) as exit_:
        table1.main(["--frames", "1", "--out", "unused"])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: frames = 1: need at least 2") and err.count("\n") == 1
    with pytest.raises(SystemExit):
        table1.main(["--patients", "p11"])
    assert capsys.readouterr().err.startswith("error: --patients 'p11': allowed p01")


def test_a_run_folder_is_reused_only_for_the_same_scenario_and_clean_revision(tmp_path, monkeypatch):
    seq = table1.sequences([table1.PATIENTS[0]], ["regular"])[0]
    revisions = iter(["a" * 40, "a" * 40, "b" * 40, "b" * 40, "b" * 40])
    clean = iter([True, True, True, False, False])
    monkeypatch.setattr(table1, "git_state", lambda: {"git_revision": next(revisions), "git_clean": next(clean)})
    first, again, other_code, dirty, dirty_again = (table1.run_sequence(seq, 2, tmp_path)["reused"] for _ in range(5))
    assert (first, again, other_code) == (False, True, False)  # a code change re-runs
    assert (dirty, dirty_again) == (False, False)  # a dirty tree's runs are never reused


def _load_full():
    spec = importlib.util.spec_from_file_location("table1_full", ROOT / "experiments" / "table1_full.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_full_table_pools_a_patient_as_its_part_table_does():
    # experiments/table1_full.py pools each row's (frames_scored, mean, std) exactly; a part-table
    # computed the same cells from the frames themselves (table1.md): the two must agree to the
    # 2 decimals printed, patient by patient and method by method.
    full = _load_full()
    part = ROOT / "experiments" / "results" / "table1_p06_p08_irregular"
    with (part / "table1.csv").open() as f:
        rows = list(csv.DictReader(f))
    lines = (part / "table1.md").read_text().splitlines()
    header = next(line for line in lines if line.startswith("| patient |")).split(" | ")
    methods = [m.strip() for m in header[3:-1]]
    checked = 0
    for line in lines:
        cells = [c.strip() for c in line.strip("|").split(" | ")]
        if not cells[0].startswith("p0"):
            continue
        for method, want in zip(methods, cells[3:-1]):
            got = full.cell(full.pooled([r for r in rows if r["patient"] == cells[0] and r["method"] == method]))
            assert got == want, (cells[0], method)
            checked += 1
    assert checked == 3 * len(methods)


def test_the_committed_parts_make_the_whole_table_once():
    # Every (patient, pattern) of the paper's table from exactly one committed part, at 900 pairs.
    full = _load_full()
    rows, sources = full.read_parts()
    sequences = {r["sequence"] for r in rows}
    assert len(sequences) == len(table1.PATIENTS) * len(table1.PATTERNS) == 30
    assert {r["frames"] for r in rows} == {"900"}
    assert all("dirty" not in s["revision"] for s in sources)  # each part quotable: a clean revision
    with pytest.raises(ValueError, match="in both"):
        full.read_parts(full.PARTS + (full.PARTS[0],))


def test_the_resolution_finding_is_read_in_millimetres_too():
    # The twin's 256 and 512 detectors image the same panel, so the finding on pixels is also
    # stated in millimetres at the isocenter: each size's mean in px times its pixel there. Rounded
    # to 2 decimals (px) and 3 (pixel), the product may differ from the printed mm by < 0.01.
    import re

    full = _load_full()
    rows, sources = full.read_parts()
    md = full.markdown(rows, sources)
    pattern = (r"\(([\d.]+) px at 256, ([\d.]+) px at 512, .*? in millimetres at the isocenter ([\d.]+) and ([\d.]+) mm, "
               r"pixels of ([\d.]+) and ([\d.]+) mm\)")
    found = [tuple(map(float, m)) for m in re.findall(pattern, md)]
    assert len(found) == 2  # the two families (every baseline ran on every sequence: no regular-only section)
    for px256, px512, mm256, mm512, pixel256, pixel512 in found:
        assert pixel256 == pytest.approx(2 * pixel512, abs=1e-3)
        assert mm256 == pytest.approx(px256 * pixel256, abs=0.01)
        assert mm512 == pytest.approx(px512 * pixel512, abs=0.01)


def test_the_full_tables_average_is_the_mean_of_its_patient_rows():
    # The paper's "average" row is the mean of the ten per-patient means: recomputed here from the
    # printed cells (each rounded to 0.005, so the mean of ten may differ from the printed by < 0.01).
    import re

    full = _load_full()
    md = full.markdown(*full.read_parts())
    lines = md.splitlines()
    methods = [m.strip() for m in next(line for line in lines if line.startswith("| patient |")).split(" | ")[2:]]
    methods[-1] = methods[-1].rstrip(" |")
    cells = [[c.strip() for c in line.strip("|").split(" | ")][2:] for line in lines if re.match(r"\| p\d\d \|", line)]
    assert len(cells) == 10
    average = dict(re.findall(r"([a-z0-9-]+) (\d+\.\d+)", md.split('the paper\'s "average": ')[1].splitlines()[0]))
    assert "template" in average and "2dr" in average
    for method, printed in average.items():
        k = methods.index(method)
        mean = sum(float(row[k].split(" ± ")[0]) for row in cells) / len(cells)
        assert float(printed) == pytest.approx(mean, abs=0.01), method
