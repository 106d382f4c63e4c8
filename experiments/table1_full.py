"""The X-ray paper's whole Table 1 on the twin (10 patients x 3 breathing patterns x 900 pairs),
put together from the committed part-tables of experiments/table1_xray.py.

The thirty sequences did not fit in one session's run; each part-table is a clean run of
table1_xray.py at its own revision, written with its provenance.json (`PARTS`). This script
reads their table1.csv rows (one per sequence x method), checks that every sequence comes
from exactly one part and that all ran the same frames, rate and image physics, and writes
OUT/table1.md: per patient and method the mean +- std of the 3D error over the patient's three
sequences (pooled exactly from each row's frames_scored, mean and population std: sum of x is
n mean, sum of x^2 is n (std^2 + mean^2)) and the failure rate (lost share of frames 1..),
the paper's figures under each patient (table1_xray.PAPER_TABLE1_PX), and its three findings
from these per-patient means, as table1_xray.findings states them. Medians and p95 are not
pooled (a row keeps only its own); the part-tables have them per sequence.

A method that ran on only some sequences (none in the committed parts now) is pooled over those,
the table says so, and it enters only the findings on the patterns where every patient has it.

Run: `python experiments/table1_full.py [--out DIR]` (seconds; reads only committed files).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path

from table1_xray import PAPER_TABLE1_PX, PATIENTS, PATTERNS

from twin.provenance import provenance, revision_label

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
PARTS = (
    # (part-table folder, patterns taken from it, patients taken from it)
    ("table1_regular", ("regular",), tuple(p.name for p in PATIENTS)),
    ("table1_irregular", ("irregular_a", "irregular_b"), ("p01", "p02", "p03", "p04", "p05")),
    ("table1_p06_p08_irregular", ("irregular_a", "irregular_b"), ("p06", "p07", "p08")),
    ("table1_p09_p10", ("irregular_a", "irregular_b"), ("p09", "p10")),
    ("table1_pl1_p01_p04", ("regular",), ("p01", "p02", "p03", "p04")),   # Pl1 alone, at 900 pairs
    ("table1_pl1_p05_p08", ("regular",), ("p05", "p06", "p07", "p08")),
    ("table1_pl1_p09_p10", ("regular",), ("p09", "p10")),
    ("table1_of_irregular", ("irregular_a", "irregular_b"), tuple(p.name for p in PATIENTS)),   # OF alone
    ("table1_pl1_irregular_p01_p03", ("irregular_a", "irregular_b"), ("p01", "p02", "p03")),   # Pl1 alone
    ("table1_pl1_irregular_p04_p06", ("irregular_a", "irregular_b"), ("p04", "p05", "p06")),
    ("table1_pl1_irregular_a_p07_p10", ("irregular_a",), ("p07", "p08", "p09", "p10")),
    ("table1_pl1_irregular_b_p07_p10", ("irregular_b",), ("p07", "p08", "p09", "p10")),
)
OUT = RESULTS / "table1_full"
METHOD_ORDER = ("2dr", "3dr", "2dr-layered", "3dr-layered", "of", "pl1", "phog", "template")
BASELINES = ("of", "pl1", "phog")


def read_parts(parts=PARTS) -> tuple[list[dict], list[dict]]:
    """(rows of the taken sequences, one provenance summary per part); raises on a sequence
    taken twice or missing, or on parts run with different frames, rate or physics."""
    rows, sources, seen = [], [], {}
    for folder, patterns, patients in parts:
        prov = json.loads((RESULTS / folder / "provenance.json").read_text())
        with (RESULTS / folder / "table1.csv").open() as f:
            taken = [r for r in csv.DictReader(f) if r["pattern"] in patterns and r["patient"] in patients]
        for r in taken:
            key = (r["sequence"], r["method"])
            if key in seen:
                raise ValueError(f"{r['sequence']} {r['method']} is in both {seen[key]} and {folder}")
            seen[key] = folder
        header = (RESULTS / folder / "table1.md").read_text().splitlines()[2]
        settings = header.split(". 3D error")[0].split("), ", 1)[1]   # "900 X-ray pairs each at 15 Hz, ... physics"
        sources.append({"folder": folder, "revision": revision_label(prov), "command": prov.get("command", ""),
                        "settings": settings, "sequences": len({r["sequence"] for r in taken}),
                        "wall_s": sum(float(r["wall_s"]) for r in {r["sequence"]: r for r in taken}.values())})
        rows += taken
    if len({s["settings"] for s in sources}) != 1:
        raise ValueError("the part-tables ran different settings: " + "; ".join(f"{s['folder']}: {s['settings']}" for s in sources))
    want = {f"{p.name}_{pattern}" for p in PATIENTS for pattern in PATTERNS}
    missing = want - {r["sequence"] for r in rows}
    if missing:
        raise ValueError(f"sequences missing from the parts: {', '.join(sorted(missing))}")
    return rows, sources


def pooled(rows: list[dict]) -> dict:
    """Mean, population std and failure rate of the 3D error, px, over the rows' scored frames."""
    ok = [r for r in rows if r["status"] == "ok" and r["frames_scored"] and int(r["frames_scored"]) > 0]
    n = sum(int(r["frames_scored"]) for r in ok)
    if not n:
        return {"mean": math.nan, "std": math.nan, "failure_rate": math.nan, "sequences": 0}
    sx = sum(int(r["frames_scored"]) * float(r["err3d_px_mean"]) for r in ok)
    sxx = sum(int(r["frames_scored"]) * (float(r["err3d_px_std"]) ** 2 + float(r["err3d_px_mean"]) ** 2) for r in ok)
    tracked = sum(int(r["frames"]) - 1 for r in ok)
    lost = sum(float(r["failure_rate"]) * (int(r["frames"]) - 1) for r in ok)
    mean = sx / n
    return {"mean": mean, "std": math.sqrt(max(sxx / n - mean ** 2, 0.0)), "failure_rate": lost / tracked,
            "sequences": len(ok)}


def cell(p: dict) -> str:
    if not math.isfinite(p["mean"]):
        return "—"
    lost = f" ({p['failure_rate']:.0%} lost)" if p["failure_rate"] > 0.05 else ""
    return f"{p['mean']:.2f} ± {p['std']:.2f}{lost}"


def findings(table: dict[str, dict[str, dict]], methods: list[str], sizes: dict[str, int],
             px_mm: dict[str, float]) -> list[str]:
    """The paper's three findings from the per-patient pooled cells (table1_xray.findings' rules;
    robustness by the failure rate alone: the p95 does not pool). The resolution finding is also
    read in millimetres at the isocenter (px_mm: each patient's pixel there), since the twin's two
    detector sizes image the same panel and the paper gives no pixel size."""
    lines = []
    paper = {m: sum(PAPER_TABLE1_PX[p][m][0] for p in PAPER_TABLE1_PX) / len(PAPER_TABLE1_PX) for m in ("2dr", "3dr") + BASELINES}
    baselines = [m for m in BASELINES if m in methods]
    patients = list(table)
    avg = {m: sum(table[p][m]["mean"] for p in patients) / len(patients) for m in methods}
    for family in (("2dr", "3dr"), ("2dr-layered", "3dr-layered")):
        wins = sum(min(table[p][f]["mean"] for f in family) < min(table[p][b]["mean"] for b in baselines) for p in patients)
        yes = max(avg[m] for m in family) < min(avg[b] for b in baselines)
        lines.append(f"- {' and '.join(family)} beat {', '.join(baselines)}: **{'reproduced' if yes else 'not reproduced'}** "
                     "(average of per-patient means: " + ", ".join(f"{m} {avg[m]:.2f}" for m in family + tuple(baselines))
                     + f" px; the better of the two beats the best baseline on {wins} of {len(patients)} patients; paper: "
                     + ", ".join(f"{m} {paper[m]:.2f}" for m in ("2dr", "3dr") + tuple(baselines)) + " px).")
    for family in (("2dr", "3dr"), ("2dr-layered", "3dr-layered")):
        by_size = {s: sum(table[p][m]["mean"] for p in patients if sizes[p] == s for m in family)
                   / (len(family) * sum(sizes[p] == s for p in patients)) for s in (256, 512)}
        mm = {s: sum(table[p][m]["mean"] * px_mm[p] for p in patients if sizes[p] == s for m in family)
              / (len(family) * sum(sizes[p] == s for p in patients)) for s in (256, 512)}
        pixel = {s: next(px_mm[p] for p in patients if sizes[p] == s) for s in (256, 512)}
        yes = by_size[512] < by_size[256]
        lines.append(f"- {'/'.join(family)}: 512x512 gives the lower pixel error than 256x256: "
                     f"**{'reproduced' if yes else 'not reproduced'}** ({by_size[256]:.2f} px at 256, {by_size[512]:.2f} px "
                     "at 512, mean of the two methods' per-patient averages; paper 1.63 and 0.69; in millimetres at the "
                     f"isocenter {mm[256]:.2f} and {mm[512]:.2f} mm, pixels of {pixel[256]:.3f} and {pixel[512]:.3f} mm).")
    return lines


def robustness(rows: list[dict]) -> list[str]:
    lines = []
    for two, three in (("2dr", "3dr"), ("2dr-layered", "3dr-layered")):
        f2, f3 = (pooled([r for r in rows if r["method"] == m])["failure_rate"] for m in (two, three))
        lines.append(f"- {three} at least as robust as {two}: **{'reproduced' if f3 <= f2 else 'not reproduced'}** "
                     f"(failure rate over all thirty sequences {f3:.3f} vs {f2:.3f}; the p95, which does not pool, "
                     "is in each part-table).")
    return lines


def markdown(rows: list[dict], sources: list[dict]) -> str:
    present = {r["method"] for r in rows}
    methods = [m for m in METHOD_ORDER if m in present]
    ran = {m: {(r["patient"], r["pattern"]) for r in rows if r["method"] == m} for m in methods}
    everywhere = {(p.name, pattern) for p in PATIENTS for pattern in PATTERNS}
    partial = {m: [f"{pattern} ({'all patients' if len(who) == len(PATIENTS) else ', '.join(who)})"
                   for pattern in PATTERNS if (who := [p.name for p in PATIENTS if (p.name, pattern) in v])]
               for m, v in ran.items() if v != everywhere}
    sizes = {r["patient"]: int(r["size_px"]) for r in rows}
    px_mm = {r["patient"]: float(r["px_at_isocenter_mm"]) for r in rows}
    table = {p.name: {m: pooled([r for r in rows if r["patient"] == p.name and r["method"] == m]) for m in methods}
             for p in PATIENTS}
    prov = provenance()
    lines = [
        "# Table 1 of the X-ray paper on the twin: all ten patients, three breathing patterns, 900 pairs",
        "",
        f"Put together by `experiments/table1_full.py` (git {revision_label(prov)}) from the committed part-tables "
        f"below; every part ran {sources[0]['settings']}. A cell is the 3D error, px at the isocenter, mean ± std "
        "over the scored frames of the patient's three sequences (regular, irregular_a, irregular_b; frame 0 and "
        "lost frames left out), with the lost share when above 5 %.",
        "",
        "| part-table | revision | sequences | wall s (sum) | command |",
        "|---|---|---|---|---|",
    ] + [f"| `experiments/results/{s['folder']}` | {s['revision']} | {s['sequences']} | {s['wall_s']:.0f} | `{s['command']}` |"
         for s in sources]
    if partial:
        lines += ["", "Ran on some sequences only (pooled over those; in no finding that needs them): "
                  + "; ".join(f"{m}: {'; '.join(v)}" for m, v in partial.items()) + "."]
    lines += ["", "| patient | size | " + " | ".join(methods) + " |", "|---|---|" + "---|" * len(methods)]
    for p in PATIENTS:
        lines.append(f"| {p.name} | {p.size_px} | " + " | ".join(cell(table[p.name][m]) for m in methods) + " |")
        paper = PAPER_TABLE1_PX[p.name]
        lines.append("| (paper) | | " + " | ".join(f"{paper[m][0]:.2f} ± {paper[m][1]:.2f}" if m in paper else ""
                                                  for m in methods) + " |")
    complete = [m for m in methods if m not in partial]
    average = {m: sum(table[p.name][m]["mean"] for p in PATIENTS) / len(PATIENTS) for m in complete}
    lines += ["", "Average of the per-patient means (px), the paper's \"average\": "
              + ", ".join(f"{m} {v:.2f}" for m, v in average.items()) + "."]
    lines += ["", "## The paper's findings on the whole table", ""]
    lines += findings(table, complete, sizes, px_mm) + robustness(rows)
    if partial:
        regular = {p.name: {m: pooled([r for r in rows if r["patient"] == p.name and r["method"] == m
                                       and r["pattern"] == "regular"]) for m in methods} for p in PATIENTS}
        on_regular = [m for m in methods if all((p.name, "regular") in ran[m] for p in PATIENTS)]
        lines += ["", "On the regular pattern alone, with every baseline that ran on all ten patients there:", ""]
        lines += findings(regular, on_regular, sizes, px_mm)
        for m in (m for m in BASELINES if m in methods and m not in on_regular):
            who = [p.name for p in PATIENTS if (p.name, "regular") in ran[m]]
            wins = sum(min(regular[p]["2dr"]["mean"], regular[p]["3dr"]["mean"]) < regular[p][m]["mean"] for p in who)
            avg = {k: sum(regular[p][k]["mean"] for p in who) / len(who) for k in ("2dr", "3dr", m)}
            lines.append(f"- {m} ran on {', '.join(who)} only: the better of 2dr and 3dr beats it on {wins} of {len(who)} "
                         "(averages " + ", ".join(f"{k} {v:.2f}" for k, v in avg.items()) + " px; paper on these: "
                         + ", ".join(f"{k} {sum(PAPER_TABLE1_PX[p][k][0] for p in who) / len(who):.2f}" for k in avg) + " px).")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=OUT, help="folder of table1.md and provenance.json")
    args = parser.parse_args(argv)
    try:
        rows, sources = read_parts()
    except (OSError, ValueError) as error:
        sys.exit(f"table1_full: {error}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table1.md").write_text(markdown(rows, sources))
    (args.out / "provenance.json").write_text(json.dumps(provenance(), indent=2) + "\n")
    print(f"wrote {args.out / 'table1.md'}", file=sys.stderr)


if __name__ == "__main__":
    main()
