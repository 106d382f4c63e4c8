"""Exact line integrals through closed triangle meshes: the DRR renderer.

For a closed mesh with outward normals, the length of a ray inside it is the sum over the
ray's crossings of the surface of (+t at exits, -t at entries), t the distance from the
source. So a weighted sum over all faces of sign * weight * t, where the weight of an
organ's faces is mu_organ - mu_parent, gives sum_k (mu_k - mu_parent(k)) L_k, the exact
line integral of the piecewise-constant attenuation (an inner organ replaces the outer
one's mu). No voxels: the only approximation is the meshes themselves.

Method: a scanline rasterizer on the CPU (numba, bands of rows dealt to the threads), one ray per
pixel center, for every view at once:

* Vertices are projected with the view's P and snapped to a fixed-point grid of
  2^-SUBPIXEL_BITS px. Edge functions are then exact int64 numbers, and a pixel center on
  an edge or a vertex is given to exactly one of the faces that share it by a tie rule
  equivalent to moving the pixel center by an infinitesimal (eps, eps^2): every ray
  crosses each closed surface as often inward as outward, even through edges and
  vertices (the double counting that ray-casting libraries show there cannot happen).
  The snap moves vertices by at most 2^-15 px (about 20 nm at the isocenter).
* The face's sign is its winding on the detector (entry or exit); depth along the central
  ray is interpolated as 1/depth, which is linear on the detector (perspective-correct),
  and turned into distance along each pixel's ray by a per-pixel factor at the end.
* The detector's rows are split in bands of BAND_ROWS, and each face is listed, in face
  order, in the bands its rows touch (a counting sort per view). The bands are dealt out to
  the threads; a thread sets up only its bands' faces, each writes only its band's rows, and each
  pixel sums its faces in face order: no reduction, and the result does not depend on the
  thread count. Nothing is built per frame but the projected vertices and the bands' lists:
  the deforming phantom costs what a rigid one does.
"""

from __future__ import annotations

from collections.abc import Sequence

import numba
import numpy as np

from twin.phantom.state import Mesh
from twin.sensors.xray.geometry import XrayView

SUBPIXEL_BITS = 14
"""Fixed-point bits below one pixel of the snapped vertex positions."""
GUARD_PX = 2.0**14
"""Largest |u|, |v| a vertex may project to, px (keeps edge functions within int64)."""
MIN_DEPTH_M = 0.02
"""Closest a vertex may be to a source along its central ray, m."""
BAND_ROWS = 32
"""Detector rows per band, a thread's unit of work: a face is set up once per band it touches, so
taller bands cost less setup, and 16 bands a view at 512 px still keep two threads even
(experiments/results/notes/xray_pair_speed.md)."""


class XrayGeometryError(ValueError):
    """A scene that cannot be imaged by a view (e.g. a mesh behind or at its source)."""


@numba.njit(cache=True, inline="always")
def _floor_steps(m, s, d):  # pragma: no cover - compiled
    """floor(m / d) as (quotient, remainder) and the step s as (quotient, remainder), for
    d > 0 (all zeros for d = 0): the state `_floor_step` advances."""
    if d == 0:
        return np.int64(0), np.int64(0), np.int64(0), np.int64(0)
    q = m // d
    qs = s // d
    return q, m - q * d, qs, s - qs * d


@numba.njit(cache=True, inline="always")
def _floor_step(q, r, qs, rs, d):  # pragma: no cover - compiled
    """floor((m + s) / d) from floor(m / d) = q, remainder r (0 <= r < d), and s = qs d + rs."""
    if d == 0:
        return q, r
    q += qs
    r += rs
    if r >= d:
        q += 1
        r -= d
    return q, r


@numba.njit(cache=True, nogil=True)
def _face_slots(w):  # pragma: no cover - compiled
    """Each face's nonzero channels of w (F, C) in channel order in its first slots, -1 after:
    channel (F, K) int64 and weight (F, K) float64, K the most any face has (at least 1)."""
    n_faces, n_channels = w.shape
    n_slots = 1
    for f in range(n_faces):
        used = 0
        for c in range(n_channels):
            if w[f, c] != 0.0:
                used += 1
        n_slots = max(n_slots, used)
    channel = np.full((n_faces, n_slots), -1, np.int64)
    weight = np.zeros((n_faces, n_slots))
    for f in range(n_faces):
        k = 0
        for c in range(n_channels):
            if w[f, c] != 0.0:
                channel[f, k] = c
                weight[f, k] = w[f, c]
                k += 1
    return channel, weight


@numba.njit(cache=True, nogil=True)
def _bin_faces(ys, faces, channel, height):  # pragma: no cover - compiled
    """The faces of each band of BAND_ROWS detector rows, per view, in face order (CSR):
    start (V, B + 1) and face (V, start[v, B]) int64. A face is in every band its pixel-center
    rows touch; faces without a channel or a row on the detector are in none."""
    n_views = ys.shape[0]
    n_bands = (height + BAND_ROWS - 1) // BAND_ROWS
    one = np.int64(1) << SUBPIXEL_BITS
    half = one >> 1
    n_faces = faces.shape[0]
    lo = np.empty((n_views, n_faces), np.int64)
    hi = np.empty((n_views, n_faces), np.int64)
    start = np.zeros((n_views, n_bands + 1), np.int64)
    for view in range(n_views):
        Y = ys[view]
        for f in range(n_faces):
            lo[view, f] = 0
            hi[view, f] = -1
            if channel[f, 0] < 0:
                continue
            y0 = Y[faces[f, 0]]
            y1 = Y[faces[f, 1]]
            y2 = Y[faces[f, 2]]
            i_lo = max(np.int64(0), -((half - min(y0, y1, y2)) >> SUBPIXEL_BITS))
            i_hi = min(np.int64(height - 1), (max(y0, y1, y2) - half) >> SUBPIXEL_BITS)
            if i_lo > i_hi:
                continue
            lo[view, f] = i_lo // BAND_ROWS
            hi[view, f] = i_hi // BAND_ROWS
            for b in range(lo[view, f], hi[view, f] + 1):
                start[view, b + 1] += 1
        for b in range(n_bands):
            start[view, b + 1] += start[view, b]
    face = np.empty((n_views, max(1, np.max(start[:, n_bands]))), np.int64)
    for view in range(n_views):
        fill = start[view, :n_bands].copy()
        for f in range(n_faces):
            for b in range(lo[view, f], hi[view, f] + 1):
                face[view, fill[b]] = f
                fill[b] += 1
    return start, face


@numba.njit(parallel=True, cache=True, nogil=True)
def _rasterize(xs, ys, inv_depth, faces, channel, weight, start, band_faces, n_threads, length_per_depth, out):  # pragma: no cover - compiled
    """Accumulate sign * w * depth over faces into their channels of out.

    xs, ys: (V, N) int64 fixed-point detector coordinates; inv_depth: (V, N) float64, 1/m;
    faces: (F, 3) int32; channel: (F, K) int64, the channels each face adds to (-1: none, the
    used ones first); weight: (F, K) float64 their weights; start, band_faces: each band's faces
    (`_bin_faces`); length_per_depth: (V, H, W) each pixel's ray length per depth along the central
    ray, the factor a band's rows get once its faces are in; out: (C, V, H, W) float64, accumulated.
    Thread t takes the jobs t, t + n_threads, ... of view * n_bands + band: each writes its own
    rows, its faces in face order, so every pixel sums its faces in the same order whatever the
    thread count. A face with one channel adds
    w / (1/depth), one with several w * depth to each (so that a two-channel scene sums exactly
    as the former two-image kernel did).
    """
    n_views = xs.shape[0]
    height, width = out.shape[2], out.shape[3]
    n_bands = start.shape[1] - 1
    n_slots = channel.shape[1]
    one = np.int64(1) << SUBPIXEL_BITS
    half = one >> 1
    n_jobs = n_views * n_bands
    for thread in numba.prange(n_threads):
        for job in range(thread, n_jobs, n_threads):  # view-major: each thread gets every view's bands alike
            view = job // n_bands
            band = job % n_bands
            row_lo = band * BAND_ROWS
            row_hi = min(row_lo + BAND_ROWS, height) - 1
            X = xs[view]
            Y = ys[view]
            Z = inv_depth[view]
            for entry in range(start[view, band], start[view, band + 1]):
                f = band_faces[view, entry]
                n_used = 0
                while n_used < n_slots and channel[f, n_used] >= 0:
                    n_used += 1
                a = faces[f, 0]
                b = faces[f, 1]
                c = faces[f, 2]
                x0 = X[a]
                y0 = Y[a]
                x1 = X[b]
                y1 = Y[b]
                x2 = X[c]
                y2 = Y[c]
                # Floor and ceiling division by `one` as arithmetic shifts (one = 2^SUBPIXEL_BITS).
                i_lo = max(row_lo, -((half - min(y0, y1, y2)) >> SUBPIXEL_BITS))
                i_hi = min(row_hi, (max(y0, y1, y2) - half) >> SUBPIXEL_BITS)
                area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
                if area == 0 or i_lo > i_hi:
                    continue
                z0 = Z[a]
                z1 = Z[b]
                z2 = Z[c]
                sign = 1.0
                if area < 0:  # counter-clockwise on the detector (v down): faces the source, an entry
                    x1, x2 = x2, x1
                    y1, y2 = y2, y1
                    z1, z2 = z2, z1
                    area = -area
                    sign = -1.0
                xmin = min(x0, x1, x2)
                xmax = max(x0, x1, x2)
                j_lo = max(np.int64(0), -((half - xmin) >> SUBPIXEL_BITS))
                j_hi = min(np.int64(width - 1), (xmax - half) >> SUBPIXEL_BITS)
                if j_lo > j_hi:
                    continue
                # Edge k is opposite vertex k; E_ab(p) = (bx - ax)(py - ay) - (by - ay)(px - ax) > 0 inside.
                # On an edge (E = 0) the pixel belongs to this face iff the face lies on the side the
                # pixel would move into under the shift (eps, eps^2): by < ay, or by == ay and bx > ax.
                t0 = 0 if (y2 < y1 or (y2 == y1 and x2 > x1)) else 1
                t1 = 0 if (y0 < y2 or (y0 == y2 and x0 > x2)) else 1
                t2 = 0 if (y1 < y0 or (y1 == y0 and x1 > x0)) else 1
                d0 = -(y2 - y1) * one  # change of E per column
                d1 = -(y0 - y2) * one
                d2 = -(y1 - y0) * one
                inv_area = 1.0 / area
                dq = (d0 * z0 + d1 * z1 + d2 * z2) * inv_area
                # Edge k's function along row i_lo, its change per row, and the column bound it sets:
                # lo >= j_lo - floor((e - t) / d) for d > 0, hi <= j_lo + floor((e - t) / -d) for d < 0,
                # the floor stepped exactly from row to row (quotient and remainder: no division per row).
                px = j_lo * one + half
                py = i_lo * one + half
                e0 = (x2 - x1) * (py - y1) - (y2 - y1) * (px - x1)
                e1 = (x0 - x2) * (py - y2) - (y0 - y2) * (px - x2)
                e2 = (x1 - x0) * (py - y0) - (y1 - y0) * (px - x0)
                s0 = (x2 - x1) * one
                s1 = (x0 - x2) * one
                s2 = (x1 - x0) * one
                q0, r0, qs0, rs0 = _floor_steps(e0 - t0, s0, abs(d0))
                q1, r1, qs1, rs1 = _floor_steps(e1 - t1, s1, abs(d1))
                q2, r2, qs2, rs2 = _floor_steps(e2 - t2, s2, abs(d2))
                w0 = sign * weight[f, 0]
                for i in range(i_lo, i_hi + 1):
                    lo = j_lo
                    hi = j_hi
                    # Columns where e + k d >= t for all three edges (exact integer bounds).
                    if d0 > 0:
                        lo = max(lo, j_lo - q0)
                    elif d0 < 0:
                        hi = min(hi, j_lo + q0)
                    elif e0 < t0:
                        hi = lo - 1
                    if d1 > 0:
                        lo = max(lo, j_lo - q1)
                    elif d1 < 0:
                        hi = min(hi, j_lo + q1)
                    elif e1 < t1:
                        hi = lo - 1
                    if d2 > 0:
                        lo = max(lo, j_lo - q2)
                    elif d2 < 0:
                        hi = min(hi, j_lo + q2)
                    elif e2 < t2:
                        hi = lo - 1
                    if lo <= hi:
                        k = lo - j_lo
                        q = ((e0 + k * d0) * z0 + (e1 + k * d1) * z1 + (e2 + k * d2) * z2) * inv_area
                        if n_used == 1:
                            row0 = out[channel[f, 0], view, i]
                            for j in range(lo, hi + 1):  # no loop-carried q: vectorizes
                                row0[j] += w0 / (q + (j - lo) * dq)
                        else:
                            for j in range(lo, hi + 1):
                                depth = 1.0 / (q + (j - lo) * dq)
                                for k in range(n_used):
                                    out[channel[f, k], view, i, j] += (sign * weight[f, k]) * depth
                    e0 += s0
                    e1 += s1
                    e2 += s2
                    q0, r0 = _floor_step(q0, r0, qs0, rs0, abs(d0))
                    q1, r1 = _floor_step(q1, r1, qs1, rs1, abs(d1))
                    q2, r2 = _floor_step(q2, r2, qs2, rs2, abs(d2))
            for ch in range(out.shape[0]):  # depth along the central ray -> distance along each pixel's ray
                for i in range(row_lo, row_hi + 1):
                    for j in range(width):
                        out[ch, view, i, j] *= length_per_depth[view, i, j]


def project_vertices(vertices_m: np.ndarray, views: Sequence[XrayView]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-point detector coordinates (V, N) int64 x2 and inverse depths (V, N) of world
    vertices (N, 3) in each view; XrayGeometryError if a vertex is at or behind a source."""
    n = len(vertices_m)
    if not np.all(np.isfinite(vertices_m)):
        bad = int((~np.isfinite(vertices_m)).any(axis=1).sum())
        raise XrayGeometryError(f"{bad} mesh vertices are not finite (NaN or inf): nothing to image")
    xs = np.empty((len(views), n), np.int64)
    ys = np.empty((len(views), n), np.int64)
    inv_depth = np.empty((len(views), n), np.float64)
    scale = float(1 << SUBPIXEL_BITS)
    for k, view in enumerate(views):
        h = vertices_m @ view.P[:, :3].T + view.P[:, 3]
        depth = h[:, 2]
        if n and depth.min() < MIN_DEPTH_M:
            raise XrayGeometryError(
                f"view {view.name!r}: part of the scene is {depth.min() * 1000:.0f} mm from the source along "
                f"its central ray (at or behind the source); move the source further out (sad_mm)")
        uv = h[:, :2] / depth[:, None]
        if n and np.abs(uv).max() > GUARD_PX:
            raise XrayGeometryError(
                f"view {view.name!r}: part of the scene projects {np.abs(uv).max():.0f} px off the detector "
                f"(more than {GUARD_PX:.0f}); it is too close to the source plane")
        xs[k] = np.rint(uv[:, 0] * scale)
        ys[k] = np.rint(uv[:, 1] * scale)
        inv_depth[k] = 1.0 / depth
    return xs, ys, inv_depth


def render_arrays(vertices_m: np.ndarray, faces: np.ndarray, weights: np.ndarray,
                  views: Sequence[XrayView], threads: int | None = None) -> np.ndarray:
    """Weighted path-length images of one triangle soup in every view.

    vertices_m: (N, 3) world, m; faces: (F, 3) int, outward normals; weights: (F,) or (F, C),
    1/m (use 1 for a path length in m). The faces of each weight group must form closed
    surfaces. Returns (V, C, H, W) float64: sum over faces of weight * (exit - entry)
    distance along each pixel-center ray (a channel costs only where faces have a nonzero
    weight in it: faces of weight 0 everywhere are skipped, which adds exactly 0). threads: numba threads
    for this call (None: numba's default, all cores); the result does not depend on it.
    """
    views = list(views)
    H, W = views[0].size_px
    if any(v.size_px != (H, W) for v in views):
        raise ValueError("all views must have the same detector size")
    weights = np.asarray(weights, np.float64)
    channels = 1 if weights.ndim == 1 else weights.shape[1]
    channel, weight = _face_slots(np.ascontiguousarray(weights.reshape(len(faces), channels)))
    xs, ys, inv_depth = project_vertices(np.asarray(vertices_m, np.float64), views)
    faces = np.ascontiguousarray(faces, np.int32)
    start, band_faces = _bin_faces(ys, faces, channel, H)
    out = np.zeros((channels, len(views), H, W))
    default_threads = numba.get_num_threads()
    n_threads = default_threads if threads is None else max(1, min(int(threads), numba.config.NUMBA_NUM_THREADS))
    numba.set_num_threads(n_threads)
    try:
        _rasterize(xs, ys, inv_depth, faces, channel, weight, start, band_faces, n_threads,
                   np.stack([view.ray_length_per_depth for view in views]), out)
    finally:
        numba.set_num_threads(default_threads)
    return out.transpose(1, 0, 2, 3)


def render_meshes(meshes: Sequence[Mesh], weights: Sequence[float], views: Sequence[XrayView]) -> np.ndarray:
    """(V, H, W) sum_k weights[k] * L_k: the line integral of closed meshes with weights
    (1/m; a path length in m for weight 1), in each view."""
    offsets = np.cumsum([0] + [len(m.vertices_m) for m in meshes])
    vertices = np.concatenate([m.vertices_m for m in meshes])
    faces = np.concatenate([m.faces + o for m, o in zip(meshes, offsets[:-1])])
    face_weights = np.concatenate([np.full(len(m.faces), float(w)) for m, w in zip(meshes, weights)])
    return render_arrays(vertices, faces, face_weights, views)[:, 0]
