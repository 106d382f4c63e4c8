"""The tube's spectrum and the polyenergetic transmission through per-material path lengths.

The spectrum is spekpy's (Poludniowski et al., Phys. Med. Biol. 66 (2021) 015005: a tungsten
anode, 12 deg, at `[xray] kvp`, filtered by `filter_mm_al` of aluminium), on its 0.5 keV grid.
The detector is energy integrating (a CsI:Tl scintillator on an a-Si panel, as on kV
imagers): its signal is the absorbed energy, so each energy counts with weight phi(E) * E
(the scintillator's absorption efficiency eta(E) is taken as 1: a 0.6 mm CsI absorbs most of
a 120 kVp beam, but not all of its top; not modelled). The grid is cut into `energy_bins`
bins of equal signal (each carries 1/B of the unattenuated signal), and each bin is imaged at
its signal-weighted mean energy. The relative intensity behind the patient is

    T = sum_b w_b exp(-sum_m mu_m(E_b) L_m),   sum_b w_b = 1,

L_m the exact path length of each ray in material m (twin.sensors.xray.drr), mu from
twin.sensors.xray.attenuation (xraydb). Beam hardening follows: -ln T / L falls with L.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from twin.blas import one_blas_thread

ANODE_ANGLE_DEG = 12.0
"""Anode angle of the tube, deg (spekpy's default; kV imaging tubes use 7-16 deg)."""


@dataclass(frozen=True)
class Spectrum:
    """A tube spectrum on a fine grid and its bins."""

    energies_kev: np.ndarray
    """(K,) the fine grid's energies, keV."""
    fluence: np.ndarray
    """(K,) photons per keV on that grid (spekpy's units, relative)."""
    bin_energies_kev: np.ndarray
    """(B,) signal-weighted mean energy of each bin, keV."""
    bin_weights: np.ndarray
    """(B,) share of the unattenuated detector signal (fluence x energy) in each bin; sums to 1."""

    @property
    def signal_weights(self) -> np.ndarray:
        """(K,) fluence x energy on the fine grid, normalized to sum 1 (the energy-integrating detector)."""
        s = self.fluence * self.energies_kev
        return s / s.sum()


@lru_cache(maxsize=8)
def _spek(kvp: float, filter_mm_al: float) -> tuple[np.ndarray, np.ndarray]:
    import spekpy

    spek = spekpy.Spek(kvp=kvp, th=ANODE_ANGLE_DEG)
    if filter_mm_al > 0.0:
        spek.filter("Al", filter_mm_al)
    k, phi = spek.get_spectrum()
    keep = phi > 0
    return np.asarray(k[keep], np.float64), np.asarray(phi[keep], np.float64)


def bin_spectrum(energies_kev: np.ndarray, fluence: np.ndarray, n_bins: int) -> Spectrum:
    """Bins of equal signal share over a fine spectrum (each fine energy wholly in one bin)."""
    s = fluence * energies_kev
    cdf = np.cumsum(s) / s.sum()
    index = np.minimum((cdf - 0.5 * s / s.sum()) * n_bins, n_bins - 1).astype(int)  # bin of each grid energy
    weights = np.bincount(index, s, n_bins)
    if np.any(weights == 0):
        raise ValueError(f"energy_bins = {n_bins} is finer than the spectrum's {len(energies_kev)} grid energies")
    mean = np.bincount(index, s * energies_kev, n_bins) / weights
    return Spectrum(energies_kev=energies_kev, fluence=fluence, bin_energies_kev=mean, bin_weights=weights / weights.sum())


def tube_spectrum(kvp: float, filter_mm_al: float, n_bins: int) -> Spectrum:
    """spekpy's spectrum at kvp behind filter_mm_al, in n_bins bins (cached per kvp and filter)."""
    k, phi = _spek(float(kvp), float(filter_mm_al))
    return bin_spectrum(k, phi, n_bins)


CHUNK_PX = 16384
"""Pixels per block of `transmission`: the block's path lengths (M x 8 bytes each) and exponents
stay in cache."""


def transmission(path_m: np.ndarray, mu_per_m: np.ndarray, weights: np.ndarray,
                 water_per_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """T = sum_b w_b exp(-sum_m mu[m, b] L_m) per pixel, and the water-equivalent thickness
    sum_m water_per_m[m] L_m (zeros if water_per_m is None).

    path_m: (M, ...) path lengths, m; mu_per_m: (M, B), 1/m; weights: (B,); water_per_m: (M,)
    water-equivalent m per m. Returns two (...) float64 arrays.

    The exponents a are summed in float64 (BLAS, one thread: twin.blas) and exponentiated in
    float32, numpy's SIMD exp (several times its float64 one without AVX-512; the exp is this
    step's cost: experiments/results/notes/xray_pair_speed.md), and the B terms summed in float32:
    T is within 6e-8 (1 + a + B) + 1.2e-7 of the float64 value, relative (a's rounding to float32,
    the exp's error, < 1 ulp, the sum's), about 1e-6 at the darkest pixels (T ~ 1e-4; 3.5e-7
    measured on the default thorax), more than three orders below the quantum noise of the
    brightest pixel (1 / sqrt(photons), photons <= 1e5)."""
    n_mat = len(path_m)
    flat = np.ascontiguousarray(path_m, np.float64).reshape(n_mat, -1)
    mu_t = np.ascontiguousarray(np.asarray(mu_per_m, np.float64).T)
    w32 = np.asarray(weights, np.float32)
    out = np.empty(flat.shape[1])
    with one_blas_thread():
        for lo in range(0, flat.shape[1], CHUNK_PX):
            exponent = (mu_t @ flat[:, lo: lo + CHUNK_PX]).astype(np.float32)  # (B, n)
            np.negative(exponent, out=exponent)
            np.exp(exponent, out=exponent)
            out[lo: lo + CHUNK_PX] = w32 @ exponent
        water = np.zeros(flat.shape[1]) if water_per_m is None else np.asarray(water_per_m, np.float64) @ flat
    return out.reshape(path_m.shape[1:]), water.reshape(path_m.shape[1:])
