"""The X-ray physics of issue 14: spectrum, mu(E), beam hardening, scatter, exposure, config.

Reference answers are computed here without the code under test's shortcuts: Beer-Lambert
integrated over spekpy's fine 0.5 keV grid with path lengths from the slab method, the
scatter floor from its closed form on a flat slab, and the pre-change monoenergetic image by
its hashes (taken from the renderer before the physics, commit b1aa035).
"""

from __future__ import annotations

import hashlib

import numpy as np
import pydantic
import pytest
import trimesh

from test_xray_drr import box_path_m
from twin.phantom.state import Mesh, PhantomState
from twin.sensors.xray import scatter as scatter_model
from twin.sensors.xray.attenuation import (
    MU_CORTICAL_BONE_PER_M,
    MU_LUNG_PER_M,
    MU_SOFT_TISSUE_PER_M,
    MU_WATER_PER_M,
    mass_attenuation_cm2_g,
    material_mu_per_m,
)
from twin.sensors.xray.config import XrayConfig
from twin.sensors.xray.pair import XrayPair
from twin.sensors.xray.spectrum import transmission, tube_spectrum

REALISTIC_BINS = 8
"""scenes/xray_realistic.toml's energy_bins."""


def box(lo, hi) -> Mesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    tm = trimesh.creation.box(extents=hi - lo)
    tm.apply_translation((hi + lo) / 2)
    return Mesh(np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int32))


FAR_LUNG = {"lung_left": box([.40, .40, -.03], [.46, .46, .03]), "tumor": box([.42, .42, -.01], [.44, .44, .01])}
"""A lung holding the tumor (the pair needs one) 0.4 m off the axis: outside both views' fields."""


def state_of(organs: dict[str, Mesh], t_s: float = 0.0) -> PhantomState:
    center = organs["tumor"].vertices_m.mean(0)
    pose = np.eye(4)
    pose[:3, 3] = center
    return PhantomState(t_s=t_s, organs=organs, tumor_world_from_body=pose, tumor_center_m=center,
                        marker_centers_m=np.zeros((0, 3)), marker_radius_m=0.0, driver_abdomen=0.0,
                        driver_chest=0.0, phase=1)


def synthetic_scene() -> PhantomState:
    """Nested boxes: body, two lungs, a blood-filled heart, a spine and a tumor in the left lung."""
    return state_of({"skin": box([-.17, -.12, -.25], [.17, .12, .25]),
                     "lung_left": box([.01, -.08, -.15], [.13, .08, .2]),
                     "lung_right": box([-.13, -.08, -.15], [-.01, .08, .2]),
                     "heart": box([-.05, -.06, -.05], [.0, .04, .05]),
                     "spine": box([-.02, -.11, -.2], [.02, -.07, .2]),
                     "tumor": box([.04, -.02, -.02], [.07, .02, .02])})


def sha(a: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]


# -- energy_bins = 1 is today's image ------------------------------------------------------

def test_energy_bins_1_reproduces_the_pre_physics_image_bit_for_bit():
    """Hashes of the clean line integrals, tumor paths, gray levels and noisy line integrals of
    this scene, written by the renderer and detector of commit b1aa035 (before the physics):
    the same bytes now (XrayConfig's defaults keep energy_bins = 1, scatter none, exposure 0)."""
    cfg = XrayConfig(size_px=256, photons=1e4, noise_sigma=0.01, blur_px=0.7)
    pair = XrayPair(cfg, 0.8, box([-.25, -.2, -.14], [.25, .2, -.13]))
    clean = pair.render_clean(synthetic_scene())
    frame = pair.corrupt(clean, np.random.default_rng(7))
    assert clean.scatter is None
    assert [sha(clean.line_integrals), sha(clean.tumor_path_m), sha(frame.images), sha(frame.line_integrals)] == \
        ["0e859ca2de2a4af5", "f60dfec426a74198", "5e02fbef170fbc4d", "cdb17f7e972abe69"]


# -- mu(E) and the spectrum ---------------------------------------------------------------

@pytest.mark.parametrize(("material", "nist_60_80"), [
    ("water", (0.2059, 0.1837)), ("soft_tissue", (0.2048, 0.1823)), ("lung", (0.2053, 0.1829)),
    ("cortical_bone", (0.3148, 0.2229))])
def test_icru44_mixtures_in_xraydb_match_nist(material, nist_60_80):
    """mu/rho of the typed ICRU-44 mass fractions over xraydb's elements against NIST SRD 126's
    tissue tables (the numbers attenuation.py's monoenergetic constants cite). Elam's and NIST's
    elemental tables differ by a few 0.1 % at these energies: 0.5 % catches a wrong fraction (one
    of O's 0.7 moved to C changes mu/rho by ~2 %)."""
    np.testing.assert_allclose(mass_attenuation_cm2_g(material, np.array([60.0, 80.0])), nist_60_80, rtol=5e-3)


@pytest.mark.parametrize(("material", "mu", "rel"), [
    ("water", MU_WATER_PER_M, 1e-2), ("soft_tissue", MU_SOFT_TISSUE_PER_M, 1e-2), ("lung", MU_LUNG_PER_M, 1e-2),
    ("cortical_bone", MU_CORTICAL_BONE_PER_M, 2.5e-2)])
def test_materials_at_70kev_agree_with_the_monoenergetic_constants(material, mu, rel):
    """At 70 keV the polyenergetic materials are the monoenergetic model's, to the error of the
    constants' log-log interpolation from NIST's 60 and 80 keV: ~0.5 % for water-like tissue (1 %
    with Elam against NIST), ~1.8 % for bone, whose calcium photoabsorption bends mu/rho more (2.5 %)."""
    assert material_mu_per_m(material, np.array([70.0]))[0] == pytest.approx(mu, rel=rel)


def test_spectrum_bins_carry_equal_signal_and_span_the_tube_voltage():
    s = tube_spectrum(120.0, 2.5, REALISTIC_BINS)
    np.testing.assert_allclose(s.bin_weights, 1.0 / REALISTIC_BINS, atol=0.5 / REALISTIC_BINS)
    assert s.bin_weights.sum() == pytest.approx(1.0)
    assert np.all(np.diff(s.bin_energies_kev) > 0) and 15.0 < s.bin_energies_kev[0] and s.bin_energies_kev[-1] < 120.0
    # More filtration hardens the beam: a higher signal-weighted mean energy.
    soft, hard = (tube_spectrum(120.0, f, 4) for f in (1.0, 6.0))
    assert np.sum(hard.bin_weights * hard.bin_energies_kev) > np.sum(soft.bin_weights * soft.bin_energies_kev) + 2.0


# -- the polyenergetic image --------------------------------------------------------------

def test_polyenergetic_slab_matches_beer_lambert_integrated_over_the_spectrum():
    """A soft-tissue slab with a cortical-bone insert across the AP beam, imaged with the
    realistic 8 bins, against sum over spekpy's 0.5 keV grid of phi(E) E exp(-sum mu(E) L) /
    sum phi(E) E with L from the slab method. The issue's bound is 0.5 % of the intensity; the
    8-bin quadrature's own error is ~0.24 % here (0.35 % on 35 cm of tissue; 12 bins: 0.11 %),
    the path lengths are exact to float rounding."""
    cfg = XrayConfig(size_px=256, energy_bins=REALISTIC_BINS, include_bed=False)
    body_lo, body_hi = np.array([-.3, -.3, -.12]), np.array([.3, .3, .12])
    bone_lo, bone_hi = np.array([-.04, -.3, -.02]), np.array([.04, .3, .02])
    organs = {"skin": box(body_lo, body_hi), "spine": box(bone_lo, bone_hi), **FAR_LUNG}
    pair = XrayPair(cfg, 1.0)  # the tumor is soft tissue: no contrast in the body
    clean = pair.render_clean(state_of(organs))
    view = pair.views[0]
    L_body, L_bone = box_path_m(view, body_lo, body_hi), box_path_m(view, bone_lo, bone_hi)
    s = tube_spectrum(cfg.kvp, cfg.filter_mm_al, cfg.energy_bins)
    e, signal = s.energies_kev, s.fluence * s.energies_kev
    mu_soft, mu_bone = material_mu_per_m("soft_tissue", e), material_mu_per_m("bone", e)
    exponent = (mu_soft[:, None] * (L_body - L_bone).ravel()[None] + mu_bone[:, None] * L_bone.ravel()[None])
    expected = (signal[:, None] * np.exp(-exponent)).sum(0) / signal.sum()
    got = np.exp(-clean.line_integrals[0].astype(np.float64)).ravel()
    error = np.abs(got / expected - 1)
    assert error.max() < 5e-3
    assert L_bone.max() > 0.039 and L_body.max() > 0.239  # the rays did cross 4 cm of bone and 24 cm of body


def test_beam_hardening_effective_mu_falls_with_thickness():
    """-ln T / L of soft tissue falls with L (the low energies go first) and stays between mu at
    the highest and lowest bin energies; with one bin (no spectrum) it is constant."""
    s = tube_spectrum(120.0, 2.5, REALISTIC_BINS)
    mu = material_mu_per_m("soft_tissue", s.bin_energies_kev)[None]
    L = np.linspace(0.01, 0.4, 40)
    T, _ = transmission(L[None], mu, s.bin_weights)
    mu_eff = -np.log(T) / L
    assert np.all(np.diff(mu_eff) < 0)
    assert mu_eff[0] / mu_eff[-1] > 1.1  # ~20 % over 1-40 cm at 120 kVp
    assert mu.min() < mu_eff.min() and mu_eff.max() < mu.max()
    T1, _ = transmission(L[None], mu[:, :1], np.ones(1))
    # T in float32's exp: -ln T within 6e-8 (1 + a) + 1.2e-7 of a = mu L >= 0.2 (spectrum.transmission)
    np.testing.assert_allclose(-np.log(T1) / L, mu[0, 0], rtol=1e-6)


def test_scatter_raises_the_floor_as_the_spr_predicts():
    """A uniform slab larger than the field: the kernel of a constant is the constant, so the
    detected intensity is P (1 + SPR(t_w)) and the line integral drops by ln(1 + SPR), t_w the
    slab's water-equivalent thickness. At the center, where the thickness varies by < 0.1 % over
    the kernel's width, to 0.5 % of that drop; without scatter, no drop."""
    T = 0.2
    lo, hi = np.array([-.5, -.5, -T / 2]), np.array([.5, .5, T / 2])
    organs = {"skin": box(lo, hi), **FAR_LUNG}
    common = dict(size_px=256, energy_bins=8, include_bed=False)
    with_scatter = XrayPair(XrayConfig(**common, scatter="kernel"), 1.0)
    without = XrayPair(XrayConfig(**common), 1.0)
    p_with = with_scatter.expose(with_scatter.render_clean(state_of(organs))).line_integrals[0]
    p_without = without.expose(without.render_clean(state_of(organs))).line_integrals[0]
    s = with_scatter.spectrum
    mean_kev = np.array([np.sum(s.bin_weights * s.bin_energies_kev)])
    t_w = T * material_mu_per_m("soft_tissue", mean_kev)[0] / material_mu_per_m("water", mean_kev)[0]
    drop = np.log1p(scatter_model.SPR_PER_M_WATER * t_w)
    assert drop > 0.3  # SPR ~ 0.6 at 20 cm: a visible floor
    assert p_without[128, 128] - p_with[128, 128] == pytest.approx(drop, rel=5e-3)
    # The floor is low-frequency: the drop varies little across the field (thickness grows 1/cos).
    assert np.ptp(p_without - p_with) < 0.1 * drop


def test_exposure_averages_the_intensity_of_its_subframes():
    """exposure_ms > 0: the pair is -ln of the mean of its sub-frames' intensities (a moving
    tumor blurs), its truth the middle state's; identical sub-frames give the still image."""
    cfg = XrayConfig(size_px=256, exposure_ms=50.0)
    pair = XrayPair(cfg, 1.0)
    times = pair.exposure_times(1.0)
    np.testing.assert_allclose(times, [0.975, 1.0, 1.025])
    body = box([-.17, -.12, -.25], [.17, .12, .25])
    states = [state_of({"skin": body, "lung_left": box([-.1, -.08, -.15], [.1, .08, .2]),
                        "tumor": box([-.02, -.02 + dy, -.02], [.02, .02 + dy, .02])}, t)
              for t, dy in zip(times, (-.01, 0.0, .01))]
    blurred = pair.render_exposure(states)
    singles = [pair.render_clean(st) for st in states]
    expected = -np.log(np.mean([np.exp(-c.line_integrals.astype(np.float64)) for c in singles], axis=0))
    np.testing.assert_allclose(blurred.line_integrals, expected, atol=1e-5)  # float32 storage
    np.testing.assert_array_equal(blurred.tumor_path_m, singles[1].tumor_path_m)
    assert blurred.t_s == 1.0
    assert not np.allclose(blurred.line_integrals, singles[1].line_integrals, atol=1e-3)
    still = pair.render_exposure([states[1]] * 3)
    np.testing.assert_allclose(still.line_integrals, singles[1].line_integrals, atol=1e-6)


def test_realistic_pair_of_the_synthetic_scene_is_finite_and_brighter_with_less_scatter():
    """The whole chain (8 bins, scatter, blur, electronic and quantum noise) gives finite images,
    and scatter lowers the line integral behind the body everywhere (never adds attenuation)."""
    cfg = XrayConfig(size_px=256, energy_bins=REALISTIC_BINS, scatter="kernel", detector_blur_px=0.8,
                     electronic_noise_quanta=2.0)
    pair = XrayPair(cfg, 0.8)
    clean = pair.render_clean(synthetic_scene())
    frame = pair.corrupt(clean, np.random.default_rng(0))
    assert np.all(np.isfinite(frame.line_integrals)) and frame.images.dtype == np.uint8
    noiseless = pair.expose(clean).line_integrals
    assert np.all(noiseless <= clean.line_integrals + 1e-6)


# -- config -------------------------------------------------------------------------------

@pytest.mark.parametrize(("update", "message"), [
    ({"scatter": "kernel"}, "needs the polyenergetic beam"),
    ({"exposure_ms": 200.0}, "shorter than the frame interval"),
    ({"energy_bins": 0}, "greater than or equal to 1"),
    ({"kvp": 200.0}, "less than or equal to 150"),
    ({"filter_mm_al": -1.0}, "greater than or equal to 0"),
    ({"scatter": "monte_carlo"}, "'none' or 'kernel'"),
    ({"detector_blur_px": 9.0}, "less than or equal to 5"),
])
def test_invalid_physics_keys_are_clear_errors(update, message):
    with pytest.raises(pydantic.ValidationError, match=message):
        XrayConfig(**update)


def test_blur_px_is_read_as_detector_blur_px():
    assert XrayConfig(blur_px=0.7).detector_blur_px == 0.7 == XrayConfig(detector_blur_px=0.7).detector_blur_px


def test_a_run_samples_each_exposure_and_records_its_middle():
    """In a run the X-ray sampler asks the phantom for every sub-frame time (in order, time only
    moves forward) and records one pair per exposure, stamped and scored at its middle."""
    from twin.config import parse_scenario
    from twin.phantom import Phantom
    from twin.run.sensors import XraySampler, sample
    from twin.sensors.xray.pair import frame_times

    scenario = parse_scenario({"scenario": {"duration_s": 0.6},
                               "xray": {"size_px": 256, "rate_hz": 5.0, "exposure_ms": 40.0}})
    phantom = Phantom(scenario, np.random.default_rng(scenario.scenario.seed))
    sampler = XraySampler(phantom, np.random.default_rng(0))
    sample(phantom, [sampler])
    pairs = frame_times(scenario.xray, 0.6)
    np.testing.assert_allclose(pairs, [0.02, 0.22, 0.42])  # no exposure starts before 0 or ends after 0.6 s
    np.testing.assert_allclose(sampler.t_s, (pairs[:, None] + [-0.02, 0.0, 0.02]).ravel())
    arrays = sampler.arrays()
    np.testing.assert_allclose(arrays["t_s"], pairs)
    assert arrays["images"].shape == (3, 2, 256, 256)
    again = Phantom(scenario, np.random.default_rng(scenario.scenario.seed))  # the same simulation
    middle = np.array([again.state_at(float(t)).tumor_center_m for t in pairs])
    np.testing.assert_allclose(arrays["gt_center_m"], middle, atol=1e-12)
    assert np.linalg.norm(middle[-1] - middle[0]) > 1e-4  # the tumor moved (0.17 mm): states differ far above atol


@pytest.mark.parametrize("mean", [3.0, 3000.0])
def test_sliced_poisson_draws_exact_poisson_counts(mean):
    """The two-thread quantum noise is Poisson: over 2^18 pixels of one mean, the sample mean and
    variance within 5 standard errors of the mean (sqrt(m / n) and sqrt((m + 2 m^2) / n), a Poisson's),
    and at mean 3 each count's frequency to the pmf (chi-square, 5 sigma of its 9 dof; a rounded
    normal, the usual shortcut, is off by far more); the same generator state gives the same counts,
    the slices their own streams."""
    from scipy import stats

    from twin.sensors.xray.detector import POISSON_SLICES, sliced_poisson

    n = 1 << 18
    counts = sliced_poisson(np.full((2, 256, 512), mean), np.random.default_rng(11)).ravel()
    assert counts.dtype == np.int64 and counts.size == n
    assert abs(counts.mean() - mean) < 5 * np.sqrt(mean / n)
    assert abs(counts.var() - mean) < 5 * np.sqrt((mean + 2 * mean**2) / n)
    if mean < 10:
        k = np.arange(10)
        expected = n * stats.poisson.pmf(k, mean)
        observed = np.bincount(np.minimum(counts, 9), minlength=10).astype(float)
        expected[-1] = n * stats.poisson.sf(8, mean)
        chi2 = np.sum((observed - expected) ** 2 / expected)
        assert chi2 < 9 + 5 * np.sqrt(2 * 9)
    again = sliced_poisson(np.full((2, 256, 512), mean), np.random.default_rng(11)).ravel()
    assert np.array_equal(counts, again)
    halves = counts.reshape(POISSON_SLICES, -1)
    assert not np.array_equal(halves[0], halves[1])


def _poisson_sum_in_child(queue):
    from twin.sensors.xray.detector import sliced_poisson

    queue.put(int(sliced_poisson(np.full(4096, 5.0), np.random.default_rng(0)).sum()))


def test_sliced_poisson_works_in_a_forked_child():
    """A process forked after the parent drew (its threads started) draws too, the same counts: a
    thread pool copied from the parent would wait for threads the child does not have."""
    import multiprocessing

    from twin.sensors.xray.detector import sliced_poisson

    parent = int(sliced_poisson(np.full(4096, 5.0), np.random.default_rng(0)).sum())
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    child = context.Process(target=_poisson_sum_in_child, args=(queue,))
    child.start()
    child.join(60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive, "the forked child's Poisson draw never finished"
    assert queue.get(timeout=5) == parent
