"""Time-of-flight imperfections of a Kinect v2 depth frame: the corruptor of twin.sensors.kinect.

The renderer produces the clean frame (exact z-depth at each pixel center, the ideal
sensor); `corrupt` turns it into what the device reports, with an explicit Generator.
Each imperfection has its own switch in `ToFNoiseConfig`; each coefficient is a module
constant with its source beside it. Where no published number exists the constant says
"assumption" and why the value was chosen.

Order (the physical chain, camera frame, metres):

1. lateral: the depth edges jitter (pixels near a discontinuity take the depth of a
   Gaussian-displaced neighbour; the registered color image, which the Kinect maps
   through the measured depth, moves with it);
2. multipath: single-bounce diffuse light of the camera's own illuminator, off every
   other lit surface, adds a phasor to the direct return (positive depth bias in
   concave corners such as torso-meets-bed; computed on the clean scene);
3. axial: zero-mean Gaussian noise sigma_z(z, theta) (Fankhauser et al. 2015);
4. interference: extra Gaussian noise where another unit's illuminator also lights the
   surface (the two units' fields overlap on the target);
5. flying pixels: mixed foreground/background depths on discontinuities;
6. invalid: 0 outside the range 0.5-4.5 m and at grazing incidence;
7. quantize: depth to whole millimetres, as the device reports uint16 mm;
8. color: sensor noise in the color image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from twin.schema import Frozen
from twin.sensors import tof_kernels

# --- configuration ---------------------------------------------------------------------------


class ToFNoiseConfig(Frozen):
    """Switches of the Kinect v2 imperfections (all on by default); built from the scenario's
    [kinect] noise and effects keys (KinectConfig.tof)."""

    axial: bool = True
    """Axial Gaussian noise growing with distance and incidence angle (Fankhauser et al. 2015)."""
    lateral: bool = True
    """Jitter of depth edges by sigma_L = 1.6 px (Fankhauser et al. 2015)."""
    flying_pixels: bool = True
    """Mixed depths between foreground and background on depth discontinuities."""
    invalid: bool = True
    """Depth 0 outside the 0.5-4.5 m range and at grazing incidence."""
    interference: bool = True
    """Extra noise where another Kinect's illuminator also lights the surface."""
    multipath: bool = True
    """Single-bounce diffuse multipath of the camera's own illuminator (bias in concave corners)."""
    quantize: bool = True
    """Depth rounded to whole millimetres, as the device reports it."""
    color: bool = True
    """Gaussian sensor noise in the color image."""


# --- coefficients ----------------------------------------------------------------------------

RANGE_M = (0.5, 4.5)
"""Operating range of the Kinect v2 depth sensor, m (Microsoft Kinect for Windows v2 specification)."""

AXIAL_MM = (1.5, -0.5, 0.3, 0.1)
"""sigma_z(z, theta) = a + b z + c z^2 + d z^1.5 theta^2 / (pi/2 - theta)^2 in mm, z in m,
theta the incidence angle: Fankhauser, Bloesch, Rodriguez, Kaestner, Hutter, Siegwart,
"Kinect v2 for Mobile Robot Navigation: Evaluation and Modeling", ICAR 2015, axial noise
model (indoor). 1.3 mm at 1 m head-on, 1.7 mm at 2 m."""

AXIAL_THETA_CAP_DEG = 85.0
"""The axial model diverges as theta -> 90 deg; with `invalid` off, theta is capped here so that
sigma stays finite (about 30 mm at 1 m). Numerical guard, not a device property."""

LATERAL_PX = 1.6
"""Lateral noise, px: Fankhauser et al. 2015 model it as constant in pixels (measured as the
jitter of a plane's edge, about independent of distance and angle); 1.6 px indoors is the
value public re-implementations of their model use. Applied to pixels near depth edges
only: on smooth surfaces the per-pixel temporal noise that paper measured is already the
axial model, so applying lateral noise there would count it twice."""

LATERAL_BAND_PX = 2
"""Pixels within this distance of a depth edge take part in the edge jitter (covers +-1.25 sigma_L)."""

EDGE_JUMP_M = 0.01
"""A depth step above this between 4-neighbours is a discontinuity, m. Assumption: smaller steps
mix into depths within a few sigma_z of either surface and are not seen as flying pixels."""

FLYING_PIXEL_PROB = 0.5
"""Probability that a pixel on a discontinuity reports a mixed depth. Assumption: ToF pixels
straddling an edge integrate both returns (Sarbolandi, Lefloch, Kolb, "Kinect range sensing:
Structured-light versus Time-of-Flight Kinect", CVIU 139, 2015, flying/mixed pixels); the
Kinect v2 pipeline removes part of them; no published residual rate."""

MAX_INCIDENCE_DEG = 80.0
"""Returns from surfaces seen more obliquely than this are invalid. Assumption: the device drops
low-amplitude (low-confidence) pixels; at 80 deg the Fankhauser model is already 6x its
head-on value at 1 m."""

INTERFERENCE_GAIN = 1.0
"""Extra noise where a second unit's illuminator lights the same surface, as a multiple of
sigma_z (total sigma = sqrt(1 + g^2) sigma_z). The surface paper reports 'infrared
interference between each other camera' in its raw clouds (Modeling section) and filters
it; the gain is an assumption (no published coefficient for two Kinect v2)."""

INTERFERENCE_TOLERANCE_M = 0.01
"""A pixel's surface point is lit by another unit if that unit sees it within this depth, m
(shadow-map test; larger than any depth error of the clean render)."""

MODULATION_HZ = (80e6, 16e6, 120e6)
"""Kinect v2 modulation frequencies, Hz (Jaremo Lawin, Forssen, Ovren, "Efficient Phase
Unwrapping using Kernel Density Estimation", ECCV 2016: 80, 16 and 120 MHz; unambiguous
range 18.75 m). The multipath bias is the per-frequency phase bias combined with weights
f^2 (the maximum-likelihood combination for equal phase noise)."""

SPEED_OF_LIGHT_M_S = 299_792_458.0

MULTIPATH_STRIDE_PX = 20
"""Multipath is summed over surface patches on a grid of this stride, px (the indirect light is
smooth; patches of 5.5 cm at 1 m, 26 x 22 over a full 512 x 424 image) and interpolated
bilinearly to every pixel."""

IR_ALBEDO = {0: 0.0, 1: 0.55, 2: 0.3, 3: 0.6, 4: 0.6}
"""Near-infrared (850 nm) diffuse albedo per label (none, skin, bed, plate, marker). Skin:
0.5-0.6 at 850 nm (Anderson & Parrish, "The optics of human skin", J Invest Dermatol 77,
1981); couch and plate: assumptions."""

_ALBEDO_LUT = np.array([IR_ALBEDO.get(k, IR_ALBEDO[4]) for k in range(256)])
"""IR albedo by label value (labels 10 and above are markers)."""

COLOR_NOISE_DN = 2.0
"""Gaussian noise of the color image, digital numbers of 8 bits, one draw per pixel shared by its
three channels (luminance noise). Assumption (a well-lit indoor scene; the calibration
corners are detected through it)."""


# --- the model -------------------------------------------------------------------------------


def axial_sigma_m(z_m: np.ndarray, theta_rad: np.ndarray) -> np.ndarray:
    """sigma_z of Fankhauser et al. 2015, m, for depths z_m (m) and incidence angles theta_rad."""
    a, b, c, d = AXIAL_MM
    z = np.asarray(z_m, dtype=np.float32)
    theta = np.minimum(np.asarray(theta_rad, dtype=np.float32), np.float32(np.deg2rad(AXIAL_THETA_CAP_DEG)))
    ratio = theta / (np.float32(np.pi / 2) - theta)
    return (a + b * z + c * z * z + d * z * np.sqrt(z) * ratio * ratio) * np.float32(1e-3)


@dataclass(frozen=True)
class Illuminator:
    """Another unit lighting the scene: its true pose and its clean depth (for the overlap test)."""

    world_from_cam: np.ndarray
    """(4, 4) float64, OpenCV camera -> world, m."""
    depth_m: np.ndarray
    """(H, W) float32 clean z-depth of that unit, 0 where nothing."""


def normals_from_gradients(z: np.ndarray, zu: np.ndarray, zv: np.ndarray, x_n: np.ndarray, y_n: np.ndarray,
                           fx_px: float, fy_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals facing the camera (..., 3) and cos(incidence) (...) from depth and its gradients.

    For a depth map z(u, v) of a pinhole camera the surface normal is parallel to
    n' = (fx z_u, fy z_v, -(z + (u - cx) z_u + (v - cy) z_v)), and n'.r = -z for the ray
    r = (x_n, y_n, 1) = ((u - cx)/fx, (v - cy)/fy, 1), so cos = z / (|n'| |r|).
    """
    nx = fx_px * zu
    ny = fy_px * zv
    nz = -(z + x_n * nx + y_n * ny)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    safe = np.where(z > 0, norm, 1.0)
    cos = np.where(z > 0, z / (safe * np.sqrt(x_n * x_n + y_n * y_n + 1.0)), 0.0)
    return np.stack([nx / safe, ny / safe, nz / safe], axis=-1), np.clip(cos, 0.0, 1.0)


def edges(depth_m: np.ndarray, jump_m: float = EDGE_JUMP_M) -> tuple[np.ndarray, np.ndarray]:
    """Pixels on a depth discontinuity between two surfaces, and the depth across it.

    Returns (mask (H, W) bool, other_m (H, W) float32): other_m is the 4-neighbour depth
    with the largest step (0 where no edge). A step to an invalid (0) neighbour is not an
    edge: a pixel half on the background mixes with no return and keeps its phase.
    Compiled: twin.sensors.tof_kernels.edges.
    """
    return tof_kernels.edges(np.ascontiguousarray(depth_m, np.float32), np.float32(jump_m))


def overlap_mask(depth_m: np.ndarray, rays: np.ndarray, world_from_cam: np.ndarray,
                 K: np.ndarray, others: Sequence[Illuminator], stride_px: int = 3) -> np.ndarray:
    """(H, W) bool: pixels whose surface point is also lit by one of `others` (shadow-map test).

    depth_m, rays: this camera's clean depth and rays with z = 1 (or a crop of both);
    K: the intrinsics of the other units (full images). Tested on every stride_px-th
    pixel in each direction and spread to the block (the lit region's border is then
    within stride_px - 1 px; interference is a property of areas, not of pixels).
    """
    if stride_px > 1:
        coarse = overlap_mask(depth_m[::stride_px, ::stride_px], rays[::stride_px, ::stride_px],
                              world_from_cam, K, others, stride_px=1)
        full = np.repeat(np.repeat(coarse, stride_px, axis=0), stride_px, axis=1)
        return full[: depth_m.shape[0], : depth_m.shape[1]] & (depth_m > 0)
    lit = np.zeros(depth_m.shape, dtype=bool)
    depth = np.ascontiguousarray(depth_m, np.float32)
    ray = np.ascontiguousarray(rays, np.float32)
    for other in others:
        # other_from_this = other_from_world @ world_from_this; each point to the other's nearest pixel
        M = (np.linalg.inv(other.world_from_cam) @ world_from_cam).astype(np.float32)
        tof_kernels.lit_by(depth, ray, M, np.asarray(K, np.float64), np.ascontiguousarray(other.depth_m, np.float32),
                           np.float32(INTERFERENCE_TOLERANCE_M), lit)
    return lit


def valid_box(depth_m: np.ndarray, margin: int = 1) -> tuple[slice, slice]:
    """Rows and columns spanning the pixels with depth > 0 (plus a margin): where the work is."""
    r0, r1, c0, c1 = tof_kernels.valid_extent(depth_m)  # compiled: ~0.1 ms a call, numpy 0.14-0.24
    if r1 == 0:
        return slice(0, 0), slice(0, 0)
    h, w = depth_m.shape
    return (slice(max(r0 - margin, 0), min(r1 + margin, h)), slice(max(c0 - margin, 0), min(c1 + margin, w)))


def _min_abs(fwd: np.ndarray, bwd: np.ndarray) -> np.ndarray:
    return np.where(np.abs(fwd) < np.abs(bwd), fwd, bwd)


def multipath_bias_m(depth_m: np.ndarray, label: np.ndarray, rays: np.ndarray, fx_px: float, fy_px: float,
                     stride_px: int = MULTIPATH_STRIDE_PX) -> np.ndarray:
    """(H, W) float32 z-depth bias from single-bounce diffuse multipath, m (0 where invalid).

    Works on any crop of an image (rays: the crop's (H, W, 3) rays). Each lit patch q (one
    per stride x stride pixels) re-emits the camera's light toward every other lit point
    p; the indirect path camera -> q -> p -> camera is longer than the direct one by
    delta = r_q + d_qp - r_p (round trip), and its amplitude relative to the direct return
    of p is (Lambertian patches, illuminator at the camera, r = range, d = distance):

        eps_q = rho_q Omega_q cos(a_q) cos(a_p) r_p^2 / (pi d_qp^2 cos(theta_p))

    with Omega_q = A_q cos(theta_q) / r_q^2 the solid angle of q's pixel block (its area
    A_q over its range squared; the cos(theta_q) of its irradiance cancels the 1/cos of
    its area), a_q, a_p the angles between the normals and the line q-p, theta_p the
    incidence at p. The measured phase per modulation frequency f is
    arg(1 + sum_q eps_q exp(i 2 pi f delta / c)); the range bias is that phase times
    c / (4 pi f), combined over MODULATION_HZ with weights f^2 and turned into z-depth.
    Patches closer than one patch size to p are left out (they are p's own surface).
    Occlusion between q and p is ignored (exact for a convex body on a plane).
    """
    h, w = depth_m.shape
    s = stride_px
    vs = np.arange(min(s // 2, h - 1), h, s)
    us = np.arange(min(s // 2, w - 1), w, s)
    if len(vs) < 2 or len(us) < 2:
        return np.zeros((h, w), dtype=np.float32)
    V, U = np.meshgrid(vs, us, indexing="ij")
    z = depth_m[V, U].astype(np.float64)
    ok = z > 0
    if ok.sum() < 2:
        return np.zeros((h, w), dtype=np.float32)
    V, U, z = V[ok], U[ok], z[ok]

    def at(dv: int, du: int) -> np.ndarray:
        return depth_m[np.clip(V + dv, 0, h - 1), np.clip(U + du, 0, w - 1)].astype(np.float64)

    big = 1e3
    zc = z
    grads = []
    for (a_dv, a_du), (b_dv, b_du) in (((0, 1), (0, -1)), ((1, 0), (-1, 0))):
        za, zb = at(a_dv, a_du), at(b_dv, b_du)
        fwd = np.where(za > 0, za - zc, big)
        bwd = np.where(zb > 0, zc - zb, big)
        g = _min_abs(fwd, bwd)
        grads.append(np.where(np.abs(g) >= big, 0.0, g))
    r = rays[V, U].astype(np.float64)
    N, _ = normals_from_gradients(zc, grads[0], grads[1], r[:, 0], r[:, 1], fx_px, fy_px)
    R = _ALBEDO_LUT[label[V, U]]
    P = r * zc[:, None]
    ray_len = np.linalg.norm(P, axis=1)
    cos_theta = np.clip(-np.einsum("ij,ij->i", N, P) / ray_len, np.cos(np.radians(MAX_INCIDENCE_DEG)), 1.0)
    solid_angle = (s * s / (fx_px * fy_px)) * (P[:, 2] / ray_len) ** 3
    weights = np.array(MODULATION_HZ) ** 2
    # only facing pairs exchange light (compiled: one pass over the pairs of patches)
    range_bias = tof_kernels.multipath_range_bias(
        np.ascontiguousarray(P), np.ascontiguousarray(N), R * solid_angle, ray_len, cos_theta, float(s), float(fx_px),
        2 * np.pi * np.array(MODULATION_HZ) / SPEED_OF_LIGHT_M_S, weights / weights.sum())
    coarse = np.zeros((len(vs), len(us)))
    coarse[ok] = range_bias * P[:, 2] / ray_len
    return _upsample(coarse, ok, s, h, w) * (depth_m > 0)


def _upsample(coarse: np.ndarray, ok: np.ndarray, s: int, h: int, w: int) -> np.ndarray:
    """Bilinear interpolation of a grid at pixels (s/2 + i s) to (h, w), normalized by the valid weights."""
    import cv2

    size = (coarse.shape[1] * s, coarse.shape[0] * s)
    num = cv2.resize(np.where(ok, coarse, 0.0).astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[:h, :w]
    den = cv2.resize(ok.astype(np.float32), size, interpolation=cv2.INTER_LINEAR)[:h, :w]
    out = np.zeros((h, w), np.float32)
    good = den > 1e-3
    out[: num.shape[0], : num.shape[1]] = np.where(good, num / np.where(good, den, 1.0), 0.0)
    return out


@dataclass(frozen=True)
class Resampling:
    """Where the lateral jitter took each moved pixel's depth from (full-image indices)."""

    v: np.ndarray
    u: np.ndarray
    source_v: np.ndarray
    source_u: np.ndarray

    def apply(self, image: np.ndarray) -> np.ndarray:
        """The image with the moved pixels taken from their sources (a copy)."""
        out = image.copy()
        out[self.v, self.u] = image[self.source_v, self.source_u]
        return out


def _resample(image: np.ndarray, resampling: Resampling, rows: slice, cols: slice) -> np.ndarray:
    out = image.copy()
    out[resampling.v - rows.start, resampling.u - cols.start] = image[resampling.source_v - rows.start,
                                                                      resampling.source_u - cols.start]
    return out


def corrupt_depth(depth_m: np.ndarray, cos_incidence: np.ndarray, label: np.ndarray,
                  rng: np.random.Generator, cfg: ToFNoiseConfig, *,
                  rays: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
                  others: Sequence[Illuminator] = ()) -> tuple[np.ndarray, Resampling | None]:
    """The depth the device reports, (H, W) float32 m, 0 where invalid, and the lateral jitter's
    resampling (None without it).

    The Kinect registers its color image to the depth image through the measured depth, so
    the registered color follows the depth's edge jitter: apply the returned resampling to
    the color image (KinectRig.corrupt does).

    depth_m: clean z-depth (the clean KinectFrame's); cos_incidence: cosine between each
    pixel's ray and the surface normal (clean), and label: what each pixel sees (for the IR
    albedo of multipath), both the frame's ground truth (twin.sensors.kinect.KinectTruth); rays,
    K: this camera's rays and intrinsics; others: the other units lighting the scene
    (interference), world_from_cam this unit's true pose. The work is done on the box
    around the valid pixels only; nothing outside it has a return.
    """
    out_full = np.zeros_like(depth_m, dtype=np.float32)
    rows, cols = valid_box(depth_m, margin=LATERAL_BAND_PX + 1)
    clean = depth_m[rows, cols]
    resampling = None
    if clean.size == 0:
        return out_full, resampling
    cos_c = cos_incidence[rows, cols]
    ray_c = rays[rows, cols]
    h, w = clean.shape
    out = clean.copy()
    cos_t = cos_c
    edge_mask, other_depth = edges(clean)
    has_edges = bool(edge_mask.any())

    if cfg.lateral and has_edges:
        vv, uu = tof_kernels.band_pixels(edge_mask, clean, LATERAL_BAND_PX)   # np.nonzero(dilated & valid)
        shift = np.rint(rng.normal(0.0, LATERAL_PX, (2, len(vv)))).astype(np.int64)
        sv, su = np.clip(vv + shift[0], 0, h - 1), np.clip(uu + shift[1], 0, w - 1)
        out[vv, uu] = clean[sv, su]
        cos_t = cos_c.copy()
        cos_t[vv, uu] = cos_c[sv, su]
        resampling = Resampling(vv + rows.start, uu + cols.start, sv + rows.start, su + cols.start)

    valid = out > 0
    if cfg.multipath:  # light transport of the real scene: computed on the clean depth
        bias = multipath_bias_m(clean, label[rows, cols], ray_c, float(K[0, 0]), float(K[1, 1]))
        out += (bias if resampling is None else _resample(bias, resampling, rows, cols)) * valid

    if cfg.axial or (cfg.interference and others):
        interference = bool(cfg.interference and others)
        lit = overlap_mask(clean, ray_c, world_from_cam, K, others) if interference else np.zeros((h, w), bool)
        normal = rng.standard_normal((h, w), dtype=np.float32)
        # out += normal x axial_sigma_m(out, arccos cos_t) x sqrt(axial + g^2 lit); out *= valid
        tof_kernels.axial_noise(out, np.ascontiguousarray(cos_t), lit, np.float32(1.0 if cfg.axial else 0.0),
                                np.float32(INTERFERENCE_GAIN ** 2), np.array(AXIAL_MM, np.float32),
                                np.float32(np.deg2rad(AXIAL_THETA_CAP_DEG)), normal, valid)

    if cfg.flying_pixels and has_edges:
        vv, uu = np.nonzero(edge_mask)
        draw = rng.random((2, len(vv)))
        mixed = draw[0] < FLYING_PIXEL_PROB
        vv, uu, frac = vv[mixed], uu[mixed], draw[1][mixed].astype(np.float32)
        out[vv, uu] = frac * out[vv, uu] + (1 - frac) * other_depth[vv, uu]

    lo, hi = RANGE_M  # invalid: 0 out of range and at grazing incidence; quantize: whole millimetres
    tof_kernels.invalid_and_quantize(out, np.ascontiguousarray(cos_t), np.float32(lo), np.float32(hi),
                                     np.float32(np.cos(np.deg2rad(MAX_INCIDENCE_DEG))), cfg.invalid, cfg.quantize)
    out_full[rows, cols] = out
    return out_full, resampling


def corrupt_color(color: np.ndarray, rng: np.random.Generator, cfg: ToFNoiseConfig,
                  box: tuple[slice, slice] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 color with Gaussian sensor noise of COLOR_NOISE_DN (if cfg.color).

    box: (rows, cols) that receive noise (default all); the rig passes the box around the
    pixels with a return (beyond it the background is a dark constant).
    """
    if not cfg.color:
        return color
    out = color.copy()
    rows, cols = box if box is not None else (slice(None), slice(None))
    crop = out[rows, cols]  # a view: the noise is added in place
    noise = rng.standard_normal(crop.shape[:2], dtype=np.float32)
    tof_kernels.add_color_noise(crop, noise, np.float32(COLOR_NOISE_DN))  # floor(x + 0.5): rounded, clipped
    return out
