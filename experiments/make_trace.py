"""Write assets/traces/irregular_60s.csv: a synthetic surrogate trace (time_s,value).

60 s at 25 Hz of the twin's own irregular breathing model (period 4.2 s, CV 0.2 for
period and amplitude, seed 20261212) with 2 % Gaussian sensor noise and an arbitrary
offset and scale, as a recorded surrogate would be. The test suite regenerates it and
checks it byte for byte, so the asset and this script cannot drift apart.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from twin.breathing import make_breathing
from twin.config import IrregularBreathing

PATH = Path(__file__).resolve().parents[1] / "assets" / "traces" / "irregular_60s.csv"


def trace_csv() -> str:
    rng = np.random.default_rng(20261212)
    cfg = IrregularBreathing(period_s=4.2, period_cv=0.2, amplitude_cv=0.2)
    t = np.arange(0.0, 60.0, 0.04)
    value = 12.0 + 30.0 * make_breathing(cfg, 60.0, rng).abdomen(t) + 0.6 * rng.standard_normal(t.size)
    return "time_s,value\n" + "".join(f"{a:.2f},{b:.3f}\n" for a, b in zip(t, value))


if __name__ == "__main__":
    PATH.parent.mkdir(parents=True, exist_ok=True)
    PATH.write_text(trace_csv())
    print(f"wrote {PATH}", file=sys.stderr)
