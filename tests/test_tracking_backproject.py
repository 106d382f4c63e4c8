"""Back-projection of the two views' points (section 2.3 of the X-ray paper)."""

import numpy as np
import pytest

from twin.tracking import TrackingInputError, XrayViews
from twin.tracking.backproject import ray_midpoint, triangulate
from twin.tracking.synthetic import pinhole_pair


@pytest.mark.parametrize("lateral_from", [-1.0, 1.0])
def test_exact_projections_return_the_point(lateral_from):
    pair = pinhole_pair(512, lateral_from=lateral_from)
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.1, 0.1, (20, 3))
    # Rays from exact projections meet at X; the solve is well conditioned (orthogonal
    # rays), so the error is round-off of metre-sized numbers: ~1e-15 m, tested at 1e-9 m.
    np.testing.assert_allclose(triangulate(pair, pair.project(X)), X, atol=1e-9)


def test_geometry_of_the_default_pair():
    pair = pinhole_pair(512)
    np.testing.assert_allclose(pair.project(np.zeros(3)), [[256, 256], [256, 256]], atol=1e-9)
    # 0.4 m / 512 px at the detector, magnification 1.5 at the isocenter.
    np.testing.assert_allclose(pair.pixel_size_m(np.zeros(3)), 0.4 / 512 / 1.5, rtol=1e-12)
    uv = pair.project(np.array([0.01, 0.02, 0.0]))
    assert uv[0, 0] > 256 and uv[0, 1] < 256  # AP: patient left to the right, superior up


def test_skew_rays_midpoint():
    origins = np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 2.0]])
    directions = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # closest points (0,0,0) and (0,1,0)
    np.testing.assert_allclose(ray_midpoint(origins, directions), [0.0, 0.5, 0.0], atol=1e-15)
    with pytest.raises(ValueError, match="parallel"):
        ray_midpoint(origins, np.array([[1.0, 0, 0], [2.0, 0, 0]]))


def test_pair_checks_the_source():
    pair = pinhole_pair(256)
    with pytest.raises(TrackingInputError, match=r"source_m\[1\].*not the centre of projection"):
        XrayViews(P=pair.P, source_m=pair.source_m + [[0, 0, 0], [0.0, 0.01, 0]], image_shape=(256, 256))
