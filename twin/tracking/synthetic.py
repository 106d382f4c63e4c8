"""Synthetic X-ray pairs with exact ground truth, for tests and benchmarks of the trackers.

Not a renderer of the phantom (that is `twin.sensors.xray`): a pinhole pair with the
default kV geometry and a textured 3D blob whose projection is computed analytically at
every pixel centre, so that motion of any sub-pixel size is rendered exactly.

- `pinhole_pair`: AP source on +z looking down -z, lateral source on -x (or +x) looking
  along +x (-x), both through the isocenter (the world origin); source-to-isocenter 1 m,
  source-to-detector 1.5 m, a 0.4 m square detector (DESIGN.md / twin.sensors.xray's
  defaults). Image axes: AP u = +x (patient left on the right), v = -y (superior up);
  lateral from -x: u = +z (anterior on the right), v = -y.
- `BlobScene`: the tumor is a uniform sphere (projected: a disk with the sphere's
  chord-length profile) carrying random 3D Gaussian texture, over a background of 3D
  Gaussians (vessels, ribs). The line integral of an isotropic 3D Gaussian is a 2D
  Gaussian of the same sigma, scaled by the magnification. The background is static, or
  translated by a fraction of the tumor's displacement (`render_sequence`'s
  anatomy_fraction: the twin's ribs move less far than its tumor, layers.py).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from twin.tracking.backproject import XrayViews
from twin.tracking.sequence import InitialTumor


def pinhole_pair(size_px: int = 512, sad_m: float = 1.0, sdd_m: float = 1.5, detector_m: float = 0.4,
                 lateral_from: float = -1.0) -> XrayViews:
    """The orthogonal pair of the default geometry as P (2, 3, 4) and sources (2, 3).

    lateral_from: -1 puts the lateral source on -x (patient right), +1 on +x.
    """
    f = sdd_m / (detector_m / size_px)
    K = np.array([[f, 0.0, size_px / 2], [0.0, f, size_px / 2], [0.0, 0.0, 1.0]])
    Ps, sources = [], []
    for toward_source in (np.array([0.0, 0.0, 1.0]), np.array([lateral_from, 0.0, 0.0])):
        forward = -toward_source
        down = np.array([0.0, -1.0, 0.0])
        right = np.cross(down, forward)
        R = np.stack([right, down, forward])
        s = sad_m * toward_source
        Ps.append(K @ np.c_[R, -R @ s])
        sources.append(s)
    return XrayViews(P=np.stack(Ps), source_m=np.stack(sources), image_shape=(size_px, size_px))


@dataclass(frozen=True)
class BlobScene:
    """A textured spherical tumor over static Gaussian anatomy. Gray levels of an 8-bit DRR."""

    radius_m: float
    """Tumor sphere radius, m."""
    body_gray: float
    """Peak gray level added by the tumor body (at the disk's centre)."""
    texture_m: np.ndarray
    """(K, 3) texture blob offsets from the tumor centre, m."""
    texture_sigma_m: np.ndarray
    """(K,) texture blob sigmas, m."""
    texture_gray: np.ndarray
    """(K,) texture blob peak gray levels (signed)."""
    background_m: np.ndarray
    """(B, 3) static anatomy blob centres, world, m."""
    background_sigma_m: np.ndarray
    """(B,) their sigmas, m."""
    background_gray: np.ndarray
    """(B,) their peak gray levels (signed)."""
    base_gray: float = 90.0
    """Gray level of the empty field."""


def make_scene(rng: np.random.Generator, radius_m: float = 0.012, body_gray: float = 40.0,
               n_texture: int = 40, texture_gray: float = 25.0, n_background: int = 400,
               background_gray: float = 20.0, field_m: float = 0.14, n_ribs: int = 0,
               rib_gray: float = 30.0) -> BlobScene:
    """A random scene: texture blobs inside the sphere, background blobs in a cube of side
    field_m, and optionally n_ribs static rib-like bars (chains of 3 mm blobs, 1 mm apart,
    sloping across the field, a few cm apart, at the depth of the chest wall)."""
    direction = rng.normal(size=(n_texture, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    offsets = direction * (radius_m * 0.85 * rng.random(n_texture) ** (1 / 3))[:, None]
    bg_m = rng.uniform(-field_m / 2, field_m / 2, (n_background, 3))
    bg_sigma = rng.uniform(0.0015, 0.008, n_background)
    bg_gray = background_gray * rng.choice([-1.0, 1.0], n_background) * rng.uniform(0.3, 1.0, n_background)
    if n_ribs:
        s = np.linspace(-field_m / 2, field_m / 2, int(field_m / 0.001))
        ribs = []
        for i in range(n_ribs):
            y0 = (i - (n_ribs - 1) / 2) * 0.035 + rng.uniform(-0.005, 0.005)
            z0 = rng.choice([-1.0, 1.0]) * 0.09  # anterior or posterior chest wall
            ribs.append(np.c_[s, y0 - 0.25 * s + 0.01 * np.sin(s / 0.03), np.full_like(s, z0)])
        ribs = np.concatenate(ribs)
        bg_m = np.r_[bg_m, ribs]
        bg_sigma = np.r_[bg_sigma, np.full(len(ribs), 0.003)]
        bg_gray = np.r_[bg_gray, np.full(len(ribs), rib_gray * 0.3)]  # overlapping blobs sum to ~rib_gray
    return BlobScene(
        radius_m=radius_m, body_gray=body_gray,
        texture_m=offsets, texture_sigma_m=radius_m * rng.uniform(0.08, 0.22, n_texture),
        texture_gray=texture_gray * rng.choice([-1.0, 1.0], n_texture) * rng.uniform(0.4, 1.0, n_texture),
        background_m=bg_m, background_sigma_m=bg_sigma, background_gray=bg_gray)


def _splat(image: np.ndarray, uv: np.ndarray, sigma_px: np.ndarray, gray: np.ndarray) -> None:
    """Add 2D Gaussians (peak `gray`) at detector points uv (K, 2) to image in place, within 4 sigma."""
    H, W = image.shape
    for (u, v), s, g in zip(uv, sigma_px, gray):
        r = 4.0 * s
        j0, j1 = max(int(u - r), 0), min(int(u + r) + 2, W)
        i0, i1 = max(int(v - r), 0), min(int(v + r) + 2, H)
        if j0 >= j1 or i0 >= i1:
            continue
        gx = np.exp(-0.5 * ((np.arange(j0, j1) + 0.5 - u) / s) ** 2)
        gy = np.exp(-0.5 * ((np.arange(i0, i1) + 0.5 - v) / s) ** 2)
        image[i0:i1, j0:j1] += g * np.outer(gy, gx)


def _disk(image: np.ndarray, uv: np.ndarray, radius_px: float, gray: float) -> None:
    """Add the projection of a uniform sphere: gray * sqrt(1 - (r / R)^2) inside radius R."""
    H, W = image.shape
    u, v = uv
    j0, j1 = max(int(u - radius_px) - 1, 0), min(int(u + radius_px) + 2, W)
    i0, i1 = max(int(v - radius_px) - 1, 0), min(int(v + radius_px) + 2, H)
    if j0 >= j1 or i0 >= i1:
        return
    du = np.arange(j0, j1) + 0.5 - u
    dv = np.arange(i0, i1) + 0.5 - v
    rho2 = (du[None, :] ** 2 + dv[:, None] ** 2) / radius_px**2
    image[i0:i1, j0:j1] += gray * np.sqrt(np.clip(1.0 - rho2, 0.0, None))


def _pixel_sizes(pair: XrayViews, points_m: np.ndarray) -> np.ndarray:
    """(N, 2) size of a pixel at each point's depth, m: proportional to the depth along the
    central ray, for views aimed at the origin (as `pinhole_pair`'s)."""
    ref = pair.pixel_size_m(np.zeros(3))
    depth0 = np.linalg.norm(pair.source_m, axis=1)
    axis = -pair.source_m / depth0[:, None]
    depth = np.einsum("nki,ki->nk", np.asarray(points_m)[:, None, :] - pair.source_m, axis)
    return ref * depth / depth0


def render_background(pair: XrayViews, scene: BlobScene, shift_m: np.ndarray | None = None) -> np.ndarray:
    """(2, H, W) float32 anatomy part of both views, the anatomy translated by shift_m (3,),
    world m (None: at rest)."""
    out = np.full((2,) + pair.image_shape, scene.base_gray, np.float64)
    points = scene.background_m if shift_m is None else scene.background_m + np.asarray(shift_m, float)
    uv = pair.project(points)
    px = _pixel_sizes(pair, points)
    for k in range(2):
        _splat(out[k], uv[:, k], scene.background_sigma_m / px[:, k], scene.background_gray)
    return out.astype(np.float32)


def render(pair: XrayViews, scene: BlobScene, center_m: np.ndarray, background: np.ndarray | None = None,
           rng: np.random.Generator | None = None, noise_gray: float = 0.0) -> np.ndarray:
    """(2, H, W) float32 views of the scene with the tumor centred at center_m (3,), world m.

    noise_gray: std of white Gaussian noise added to each pixel (gray levels; needs rng).
    """
    img = (render_background(pair, scene) if background is None else background).astype(np.float64)
    center = np.asarray(center_m, float)
    uv_tex = pair.project(center + scene.texture_m)
    uv_c = pair.project(center)
    px = pair.pixel_size_m(center)
    for k in range(2):
        _disk(img[k], uv_c[k], scene.radius_m / px[k], scene.body_gray)
        _splat(img[k], uv_tex[:, k], scene.texture_sigma_m / px[k], scene.texture_gray)
    if noise_gray > 0.0:
        if rng is None:
            raise ValueError("noise needs an rng")
        img += rng.normal(0.0, noise_gray, img.shape)
    return np.clip(img, 0.0, 255.0).astype(np.float32)


def render_sequence(pair: XrayViews, scene: BlobScene, centers_m: np.ndarray,
                    rng: np.random.Generator | None = None, noise_gray: float = 0.0,
                    anatomy_fraction: float = 0.0) -> np.ndarray:
    """(T, 2, H, W) float32 sequence with the tumor at centers_m (T, 3).

    anatomy_fraction: the anatomy (background blobs and ribs) moves by this fraction of the
    tumor's displacement from frame 0 (0: static; the twin's ribs move less far than a
    lower-lobe tumor, layers.py)."""
    centers = np.asarray(centers_m, float)
    if anatomy_fraction == 0.0:
        background = render_background(pair, scene)
        return np.stack([render(pair, scene, c, background, rng, noise_gray) for c in centers])
    return np.stack([render(pair, scene, c, render_background(pair, scene, anatomy_fraction * (c - centers[0])),
                            rng, noise_gray) for c in centers])


def breathing_centers(n_frames: int, rate_hz: float = 5.0, period_s: float = 4.0, si_mm: float = 15.0,
                      ap_mm: float = 4.0, lr_mm: float = 1.5, n: int = 2,
                      rest_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """(T, 3) tumor centers, world m, sampled at rate_hz: Lujan breathing
    z(t) = z0 - b cos^(2n)(pi t / tau) per axis with peak-to-peak amplitudes (lr, si, ap) mm.
    t = 0 is end-inhale, the tumor furthest inferior (-y) and anterior (+z); it returns to
    rest_m at exhale, where it spends the longer part of the cycle."""
    t = np.arange(n_frames) / rate_hz
    shape = np.cos(np.pi * t / period_s) ** (2 * n)  # 1 at end-inhale (t = 0), 0 at exhale
    amp = np.array([lr_mm, -si_mm, ap_mm]) * 1e-3
    return np.asarray(rest_m, float) + shape[:, None] * amp


def initial_tumor(pair: XrayViews, scene: BlobScene, center_m: np.ndarray) -> InitialTumor:
    """The known tumor at t = 0: its center and the projected bounding box of its sphere."""
    center = np.asarray(center_m, float)
    uv = pair.project(center)
    r_px = scene.radius_m / pair.pixel_size_m(center)
    box = np.stack([uv[:, 0] - r_px, uv[:, 1] - r_px, uv[:, 0] + r_px, uv[:, 1] + r_px], axis=1)
    return InitialTumor(center_m=center, box_px=box)
