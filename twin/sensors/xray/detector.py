"""The flat-panel detector: from exact line integrals to noisy gray-level images.

Clean first, corrupt second (DESIGN.md): the renderer gives the exact line integral
p = sum mu L (dimensionless) per pixel; the detector turns it into counts, adds noise, takes
the log back and quantizes:

    I = photons * exp(-p)                      expected counts (Beer-Lambert)
    I <- gaussian_blur(I, blur_px)             scintillator / panel point spread (intensity)
    N ~ Poisson(I)                             quantum noise (photons > 0)
    p' = -ln(max(N, 1/2) / photons) + n,  n ~ Normal(0, noise_sigma)   log transform, white noise
    gray = round((p' - lo) / (hi - lo) * (2^bits - 1)), clipped to [0, 2^bits - 1]

N = 0 (no photon reached the pixel) is read as half a photon, the detector's floor, so a
pixel never becomes infinite. More attenuation is brighter, as in DRRs.

With the polyenergetic physics the intensity is the primary plus scatter, I = photons (P + S),
and the panel adds its electronic noise to the counts, N <- N + Normal(0, electronic_noise_quanta),
before the log (`corrupt_intensity`; N drawn in slices on two threads, `sliced_poisson`). Without
scatter and electronic noise the chain above runs unchanged (`corrupt`), so energy_bins = 1 gives
today's images bit for bit.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from scipy.ndimage import gaussian_filter

from twin.sensors.xray.config import XrayConfig
from twin.stages import stage

ELECTRONIC_NOISE_QUANTA = 2.0
"""A realistic `[xray] electronic_noise_quanta`: an a-Si:H flat panel's additive noise of a few
thousand electrons per pixel against ~1000-2000 electrons per absorbed diagnostic x-ray
(Siewerdsen et al., Med. Phys. 24 (1997) 71; orders of magnitude, not checked against their
tables here): about 2 quanta. scenes/xray_realistic.toml uses it."""


def blur(line_integral: np.ndarray, sigma_px: float) -> np.ndarray:
    """The line integral seen through a Gaussian point spread on the intensity, over the
    last two axes (each image apart); identity for sigma_px = 0."""
    if sigma_px <= 0.0:
        return line_integral
    intensity = np.exp(-np.asarray(line_integral, np.float64))
    sigma = (0.0,) * (intensity.ndim - 2) + (sigma_px, sigma_px)
    return -np.log(gaussian_filter(intensity, sigma, mode="nearest"))


def expected_counts(line_integral: np.ndarray, photons: float) -> np.ndarray:
    """Mean detected photons per pixel, I = photons * exp(-p) (Beer-Lambert), float64."""
    return photons * np.exp(-np.asarray(line_integral, np.float64))


def add_noise(line_integral: np.ndarray, photons: float, noise_sigma: float,
              rng: np.random.Generator) -> np.ndarray:
    """Quantum (Poisson, photons > 0) then white Gaussian (noise_sigma > 0) noise on a
    line-integral image; float32 (the log and the Gaussian are drawn in float32: the
    Poisson draw, exact, is most of the cost)."""
    p = np.asarray(line_integral, np.float32)
    if photons > 0.0:
        counts = rng.poisson(expected_counts(p, photons))
        p = -np.log(np.maximum(counts, 0.5).astype(np.float32) * np.float32(1.0 / photons))
    if noise_sigma > 0.0:
        p = p + np.float32(noise_sigma) * rng.standard_normal(p.shape, dtype=np.float32)
    return np.array(p, np.float32)


def corrupt(line_integral: np.ndarray, cfg: XrayConfig, rng: np.random.Generator,
            scatter: np.ndarray | None = None) -> np.ndarray:
    """Blur and noise of the config on clean line integrals (..., H, W) (and the scatter's
    relative intensity, same shape, if any); float32. Its wall time is stage `xray.noise` (twin.stages)."""
    with stage("xray.noise"):
        if scatter is None and cfg.electronic_noise_quanta == 0.0:
            return add_noise(blur(line_integral, cfg.detector_blur_px), cfg.photons, cfg.noise_sigma, rng)
        return corrupt_intensity(intensity(line_integral, scatter, cfg.detector_blur_px), cfg, rng)


def intensity(line_integral: np.ndarray, scatter: np.ndarray | None, sigma_px: float) -> np.ndarray:
    """Relative intensity exp(-p) + S seen through the detector's Gaussian PSF, float32."""
    i = np.exp(-np.asarray(line_integral, np.float32))
    if scatter is not None:
        i = i + scatter
    if sigma_px > 0.0:
        i = gaussian_filter(i, (0.0,) * (i.ndim - 2) + (sigma_px, sigma_px), mode="nearest")
    return i


def corrupt_intensity(relative: np.ndarray, cfg: XrayConfig, rng: np.random.Generator) -> np.ndarray:
    """Quantum, electronic and log-domain noise on a relative intensity image; line integrals, float32."""
    if cfg.photons > 0.0:
        counts = sliced_poisson(cfg.photons * relative, rng).astype(np.float32)
        if cfg.electronic_noise_quanta > 0.0:
            counts += np.float32(cfg.electronic_noise_quanta) * rng.standard_normal(counts.shape, dtype=np.float32)
        p = -np.log(np.maximum(counts, np.float32(0.5)) * np.float32(1.0 / cfg.photons))
    else:
        p = -np.log(relative).astype(np.float32)
    if cfg.noise_sigma > 0.0:
        p = p + np.float32(cfg.noise_sigma) * rng.standard_normal(p.shape, dtype=np.float32)
    return np.array(p, np.float32)


POISSON_SLICES = 2
"""The full-physics quantum noise is drawn in this many slices of the image, each from its own
child stream of the frame's generator (Generator.spawn), at once on as many threads (numpy's
generators release the GIL while they fill an array; the draw is the costliest step of the
detector: experiments/results/notes/xray_pair_speed.md). Each count is still an exact Poisson
draw; the slice count is fixed, so the images do not depend on the machine's cores."""
_poisson_pool: tuple[int, ThreadPoolExecutor] | None = None


def _threads() -> ThreadPoolExecutor:
    """This process's pool for the slices (a forked child gets its own: the parent's threads are not
    in it, and a pool copied from the parent would wait for them forever)."""
    global _poisson_pool
    if _poisson_pool is None or _poisson_pool[0] != os.getpid():
        _poisson_pool = os.getpid(), ThreadPoolExecutor(POISSON_SLICES, thread_name_prefix="poisson")
    return _poisson_pool[1]


def sliced_poisson(mean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Independent Poisson counts (int64, mean's shape) of the means, POISSON_SLICES slices drawn
    in parallel from rng's next POISSON_SLICES children (rng's own stream is not advanced)."""
    flat = np.ascontiguousarray(mean).reshape(-1)
    ends = np.linspace(0, flat.size, POISSON_SLICES + 1).astype(int)
    counts = np.empty(flat.size, np.int64)

    def draw(k: int, child: np.random.Generator) -> None:
        counts[ends[k]: ends[k + 1]] = child.poisson(flat[ends[k]: ends[k + 1]])

    pool = _threads()
    for job in [pool.submit(draw, k, child) for k, child in enumerate(rng.spawn(POISSON_SLICES))]:
        job.result()
    return counts.reshape(np.shape(mean))


def gray_levels(bits: int) -> int:
    return (1 << bits) - 1


def quantize(line_integral: np.ndarray, window: tuple[float, float], bits: int) -> np.ndarray:
    """Gray-level image (uint8 for 8 bits, uint16 for 16) of line integrals in window
    (NaN reads as the window's low end)."""
    lo, hi = window
    top = gray_levels(bits)
    scaled = (np.asarray(line_integral, np.float32) - np.float32(lo)) * np.float32(top / (hi - lo))
    np.nan_to_num(scaled, copy=False, nan=0.0)
    np.clip(scaled, 0, top, out=scaled)
    return np.rint(scaled, out=scaled).astype(np.uint8 if bits == 8 else np.uint16)


def dequantize(image: np.ndarray, window: tuple[float, float], bits: int) -> np.ndarray:
    """Line integrals (float32) that gray levels stand for (the inverse of quantize, to within
    half a gray level; clipped pixels stay at the window's ends)."""
    lo, hi = window
    return (lo + np.asarray(image, np.float64) * ((hi - lo) / gray_levels(bits))).astype(np.float32)
