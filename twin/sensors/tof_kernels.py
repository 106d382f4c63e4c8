"""Compiled per-pixel loops of the Kinect's clean render and corruption (twin.sensors.tof_noise,
twin.sensors.kinect): each is the numpy expression it replaces, written as one pass over the
pixels in the same floating-point operations (float32 where numpy works in float32), so the
frames are those of the numpy code up to the last bit of a library function (arccos, cos,
sin, arctan2).

Why compiled: numpy ran each of these as 10-30 array passes (a Kinect frame's corruption was
half of the 106 ms noisy pair of issue 16), and numpy's glue holds the interpreter lock between
passes, so the Kinect lane kept the simulation's thread waiting. These loops release it
(nogil) and make one pass. The random draws stay in numpy, in the same order and sizes.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}

# --- the clean render: incidence from the depth image ------------------------------------------


@numba.njit(**_JIT)
def linear_depth(window_depth, znear, zfar):
    """(H, W) float32 linear z-depth, m, of an OpenGL depth read-back (window depth d in [0, 1],
    GL's first row at the bottom: flipped), 2 n f / (f + n - (2 d - 1)(f - n)) in float32, 0
    where d >= 1 (nothing hit). The mask multiplies (x 1 or x 0: exact for a finite positive
    depth) so that the loop vectorizes: 0.25 ms a frame, where numpy's seven passes took 0.5."""
    h, w = window_depth.shape
    depth = np.empty((h, w), np.float32)
    two_nf = np.float32(2.0) * znear * zfar
    f_plus_n, f_minus_n = zfar + znear, zfar - znear
    one, two = np.float32(1.0), np.float32(2.0)
    for i in range(h):
        src = window_depth[h - 1 - i]
        dst = depth[i]
        for j in range(w):
            d = src[j]
            dst[j] = two_nf / (f_plus_n - (d * two - one) * f_minus_n) * np.float32(d < one)
    return depth


@numba.njit(**_JIT)
def valid_extent(depth):
    """(first row, last row + 1, first column, last column + 1) of the pixels with depth > 0,
    (0, 0, 0, 0) when none (twin.sensors.tof_noise.valid_box)."""
    h, w = depth.shape
    r0, r1, c0, c1 = h, -1, w, -1
    for i in range(h):
        row = depth[i]
        count = 0
        for j in range(w):  # a count vectorizes; a scan that stops at the first return does not
            count += row[j] > 0
        if count == 0:
            continue
        first, last = 0, w - 1
        while not row[first] > 0:
            first += 1
        while not row[last] > 0:
            last -= 1
        r0, r1 = min(r0, i), i
        c0, c1 = min(c0, first), max(c1, last)
    if r1 < 0:
        return 0, 0, 0, 0
    return r0, r1 + 1, c0, c1 + 1


@numba.njit(**_JIT)
def depth_gradients(z):
    """(dz/du, dz/dv) float32 of a float32 depth image (twin.sensors.tof_noise.depth_gradients)."""
    h, w = z.shape
    big = np.float32(1e6)
    inv = np.zeros((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            if z[i, j] > 0:
                inv[i, j] = np.float32(1.0) / z[i, j]
    zu = np.zeros((h, w), np.float32)
    zv = np.zeros((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            here = z[i, j] > 0
            fwd = inv[i, j + 1] - inv[i, j] if j + 1 < w and here and z[i, j + 1] > 0 else big
            bwd = inv[i, j] - inv[i, j - 1] if j >= 1 and here and z[i, j - 1] > 0 else big
            g = fwd if abs(fwd) < abs(bwd) else bwd
            zu[i, j] = 0.0 if abs(g) >= big else -z[i, j] * z[i, j] * g
            fwd = inv[i + 1, j] - inv[i, j] if i + 1 < h and here and z[i + 1, j] > 0 else big
            bwd = inv[i, j] - inv[i - 1, j] if i >= 1 and here and z[i - 1, j] > 0 else big
            g = fwd if abs(fwd) < abs(bwd) else bwd
            zv[i, j] = 0.0 if abs(g) >= big else -z[i, j] * z[i, j] * g
    return zu, zv


@numba.njit(**_JIT)
def incidence(z, rays, fx, fy):
    """(H, W) float32 cos(incidence) of a float32 depth crop and its rays (twin.sensors.kinect.incidence)."""
    zu, zv = depth_gradients(z)
    h, w = z.shape
    cos = np.zeros((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            if not z[i, j] > 0:
                continue
            rx, ry = rays[i, j, 0], rays[i, j, 1]
            nx = fx * zu[i, j]
            ny = fy * zv[i, j]
            nz = z[i, j] + rx * nx + ry * ny
            norm2 = nx * nx + ny * ny + nz * nz
            ray2 = rx * rx + ry * ry + np.float32(1.0)
            c = z[i, j] / np.sqrt(norm2 * ray2)
            cos[i, j] = min(c, np.float32(1.0))
    return cos


@numba.njit(**_JIT)
def shade(label, cos, albedo_lut, ambient, diffuse):
    """(H, W, 3) uint8 albedo x light of twin.sensors.kinect.shade's label pass: light =
    uint8(ambient + diffuse cos) (float32, truncated), 255 on the background (label 0); each
    channel rint(albedo x light / 255) in float32, which is OpenCV's saturating multiply with
    scale 1/255 on every one of the 256 x 256 pairs (checked exhaustively in tests/test_kinect.py)."""
    h, w = label.shape
    out = np.empty((h, w, 3), np.uint8)
    inv = np.float32(1.0 / 255.0)
    for i in range(h):
        for j in range(w):
            k = label[i, j]
            light = np.float32(255.0) if k == 0 else np.float32(np.uint8(ambient + diffuse * cos[i, j]))
            for c in range(3):
                out[i, j, c] = np.uint8(np.rint(np.float32(albedo_lut[k, c]) * light * inv))
    return out


# --- the corruption ------------------------------------------------------------------------------


@numba.njit(**_JIT)
def edges(d, jump_m):
    """(mask, other_m) of twin.sensors.tof_noise.edges; jump_m float32. Each pixel's largest step
    to a valid 4-neighbour, the first of right, left, down, up on ties (numpy's order)."""
    h, w = d.shape
    mask = np.zeros((h, w), np.bool_)
    other = np.zeros((h, w), np.float32)
    for i in range(h):
        for j in range(w):
            z = d[i, j]
            if not z > 0:
                continue
            step = np.float32(0.0)
            across = np.float32(0.0)
            for di, dj in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                a, b = i + di, j + dj
                if 0 <= a < h and 0 <= b < w and d[a, b] > 0:
                    jump = abs(d[a, b] - z)
                    if jump > step:
                        step, across = jump, d[a, b]
            if step > jump_m:
                mask[i, j] = True
                other[i, j] = across
    return mask, other


@numba.njit(**_JIT)
def band_pixels(mask, d, radius):
    """(v, u) int64 of the pixels with d > 0 within `radius` 4-neighbour steps (L1 distance) of a
    mask pixel, in row-major order (np.nonzero(dilated mask & (d > 0)))."""
    h, w = mask.shape
    near = np.zeros((h, w), np.bool_)
    for i in range(h):
        for j in range(w):
            if mask[i, j]:  # spread each edge pixel to its L1 ball
                for a in range(max(i - radius, 0), min(i + radius, h - 1) + 1):
                    reach = radius - abs(a - i)
                    for b in range(max(j - reach, 0), min(j + reach, w - 1) + 1):
                        near[a, b] = True
    n = 0
    for i in range(h):
        for j in range(w):
            near[i, j] = near[i, j] and d[i, j] > 0
            n += near[i, j]
    v = np.empty(n, np.int64)
    u = np.empty(n, np.int64)
    k = 0
    for i in range(h):
        for j in range(w):
            if near[i, j]:
                v[k], u[k] = i, j
                k += 1
    return v, u


@numba.njit(**_JIT)
def lit_by(depth, rays, M, K, other_depth, tolerance_m, hit):
    """Set hit[i, j] where this camera's surface point (depth, rays, float32) is seen by the other
    unit (M: other_from_this float32 (4, 4), K: its intrinsics float64, other_depth: its clean
    depth) within tolerance_m (float32): the shadow-map test of tof_noise.overlap_mask."""
    h, w = depth.shape
    ho, wo = other_depth.shape
    for i in range(h):
        for j in range(w):
            z = depth[i, j]
            if z == 0:
                continue
            x, y, zz = rays[i, j, 0] * z, rays[i, j, 1] * z, rays[i, j, 2] * z
            qx = M[0, 0] * x + M[0, 1] * y + M[0, 2] * zz + M[0, 3]
            qy = M[1, 0] * x + M[1, 1] * y + M[1, 2] * zz + M[1, 3]
            qz = M[2, 0] * x + M[2, 1] * y + M[2, 2] * zz + M[2, 3]
            if not qz > np.float32(1e-3):
                continue
            inv = np.float32(1.0) / qz
            uq = math.floor(K[0, 0] * qx * inv + K[0, 2] + 0.5)
            vq = math.floor(K[1, 1] * qy * inv + K[1, 2] + 0.5)
            if 0 <= uq < wo and 0 <= vq < ho:
                seen = other_depth[int(vq), int(uq)]
                if seen > 0 and abs(seen - qz) < tolerance_m:
                    hit[i, j] = True


@numba.njit(**_JIT)
def multipath_range_bias(P, N, reflect, ray_len, cos_theta, patch_px, fx_px, k_rad_m, weights):
    """(n,) range bias, m, of the n lit patches (twin.sensors.tof_noise.multipath_bias_m): for
    each patch p, the sum over facing patches q of eps_pq exp(i k delta_pq) at each modulation
    wavenumber k, its phase turned into range and weighted. P, N: (n, 3) points and unit
    normals; reflect: albedo x solid angle; patches nearer than ray_len[p] x patch_px / fx_px
    are p's own surface. Sums run over q in order from 0, as numpy's bincount does."""
    n = len(P)
    nk = len(k_rad_m)
    out = np.zeros(n)
    re = np.empty(nk)
    im = np.empty(nk)
    for p in range(n):
        re[:] = 0.0
        im[:] = 0.0
        near = ray_len[p] * patch_px / fx_px
        gain_p = ray_len[p] ** 2 / (np.pi * cos_theta[p])
        for q in range(n):
            dx, dy, dz = P[q, 0] - P[p, 0], P[q, 1] - P[p, 1], P[q, 2] - P[p, 2]
            dist = np.sqrt(dx * dx + dy * dy + dz * dz)
            if dist < near:
                continue
            cos_p = (N[p, 0] * dx + N[p, 1] * dy + N[p, 2] * dz) / dist
            cos_q = -(N[q, 0] * dx + N[q, 1] * dy + N[q, 2] * dz) / dist
            if not (cos_p > 0 and cos_q > 0):
                continue
            eps = reflect[q] * cos_p * cos_q / (dist * dist) * gain_p
            delta = ray_len[q] + dist - ray_len[p]
            for f in range(nk):
                re[f] += eps * np.cos(k_rad_m[f] * delta)
                im[f] += eps * np.sin(k_rad_m[f] * delta)
        for f in range(nk):
            out[p] += weights[f] * np.arctan2(im[f], 1.0 + re[f]) / (2 * k_rad_m[f])
    return out


@numba.njit(**_JIT)
def axial_noise(out, cos_t, lit, axial, gain2, coefficients, theta_cap, normal, valid):
    """out += normal x sigma_z(out, arccos cos_t) x sqrt(axial + gain2 lit), then out *= valid, in
    place (float32; sigma_z of tof_noise.axial_sigma_m with `coefficients` a, b, c, d in mm)."""
    a, b, c, d = coefficients[0], coefficients[1], coefficients[2], coefficients[3]
    half_pi = np.float32(np.pi / 2)
    h, w = out.shape
    for i in range(h):
        for j in range(w):
            if not valid[i, j]:
                out[i, j] = 0.0
                continue
            theta = min(np.float32(np.arccos(cos_t[i, j])), theta_cap)
            ratio = theta / (half_pi - theta)
            z = out[i, j]
            sigma = (a + b * z + c * z * z + d * z * np.sqrt(z) * ratio * ratio) * np.float32(1e-3)
            variance = axial + (gain2 if lit[i, j] else np.float32(0.0))
            out[i, j] = z + normal[i, j] * (sigma * np.sqrt(variance))


@numba.njit(**_JIT)
def invalid_and_quantize(out, cos_t, lo_m, hi_m, cos_min, invalid, quantize):
    """In place: 0 outside [lo_m, hi_m] or where cos_t < cos_min (if invalid), then whole
    millimetres, half to even (if quantize); float32."""
    h, w = out.shape
    for i in range(h):
        for j in range(w):
            z = out[i, j]
            if invalid and not (z >= lo_m and z <= hi_m and cos_t[i, j] >= cos_min):
                z = np.float32(0.0)
            if quantize:
                z = np.float32(np.rint(z * np.float32(1000.0))) / np.float32(1000.0)
            out[i, j] = z


@numba.njit(**_JIT)
def add_color_noise(color, noise, sigma_dn):
    """In place on an (H, W, 3) uint8 crop: each pixel's channels + sigma_dn x noise (one draw
    per pixel, float32), rounded half up and clipped to 0-255 (tof_noise.corrupt_color)."""
    h, w, channels = color.shape
    for i in range(h):
        for j in range(w):
            shift = noise[i, j] * sigma_dn + np.float32(0.5)
            for k in range(channels):
                value = np.float32(color[i, j, k]) + shift
                color[i, j, k] = np.uint8(min(max(value, np.float32(0.0)), np.float32(255.0)))
