"""Scoring: the one place where estimates meet ground truth.

One module per kind of estimate: `tracking` (X-ray trackers, the X-ray paper's 3D error),
`surface` (the surface paper's surrogates). Nothing outside this package reads an estimate
and the truth together.
"""

from twin.scoring.surface import surface_metrics
from twin.scoring.tracking import xray_tracking_metrics

__all__ = ["surface_metrics", "xray_tracking_metrics"]
