"""The training frame split into the tumor's own projection and the anatomy over it (2DR, 3DR training).

Why: an X-ray is a sum of line integrals, so a view is the tumor's projection added to the
anatomy's, I_0 = T + B. The paper's training (section 2.1, Figure 3) warps the whole of I_0
by each hypothesis, i.e. it assumes that everything in the window moves with the tumor.
That holds where the window is filled with texture that moves with the tumor (the
vessels of a real 4DCT lung); in the twin the lung is homogeneous and the window holds a
faint tumor over ribs and chest wall that move less far than it and whose gradients
outweigh the tumor's around it, so the paper's model reads the anatomy: it follows the
tumor at a fraction of its motion, and follows the anatomy even with no tumor in the scene.

`regression.LieRegression` therefore moves the two layers independently in training: the
tumor layer by the hypothesis, the anatomy by an independent translation (RegressionParams
.anatomy_shift_mm), so that the regression learns to read the tumor and to ignore the
anatomy. Tracking itself is unchanged (features of the raw frame in the previous window).

The tumor layer (`fit_tumor_layer`): only the tumor's box at t = 0 is known (InitialTumor),
not its outline, so the layer is modelled as a radial profile over the ellipse inscribed
in the box, T(u, v) = f(rho), rho the ellipse-normalized radius, f piecewise linear on the
knots `KNOTS` (f = 0 beyond the last). f is fitted by least squares on image GRADIENTS
over the box grown by `REGION` (min over f of |grad(I_0 - f(rho))|^2): the anatomy is a
sum of bands and edges whose gradients are nearly orthogonal to the radial basis', and
the fit is linear (8 unknowns). Against the exact tumor layer of the twin (the run
rendered again without the tumor) it came closer than inpainting the anatomy across the
box, than angular terms or a star-shaped outline (they fit the ribs), and, on the
polytope, than an ellipsoid's chord profile.

Limits: a textured tumor's texture is not in the radial profile; it stays in the anatomy
layer, which the model learns to ignore (it tracks the outline). Anatomy that is itself
radial at the tumor's scale, or brighter than the tumor and crossing its centre, leaks
into the fit (synthetic.py scenes; tests/test_tracking_layers.py).

History and ablations: experiments/results/notes/tumor_layer.md.
"""

from __future__ import annotations

import numpy as np

KNOTS = (0.0, 0.2, 0.4, 0.6, 0.75, 0.9, 1.0, 1.1, 1.25)
"""Knots of the piecewise-linear radial profile, in units of the box's inscribed-ellipse
radius; f(last knot) = 0. Knots beyond 1 let a polytope's corners out of the ellipse."""
REGION = 1.4
"""The fit uses the pixels within REGION times the box's half sizes of its centre."""


def _radial_basis(rho: np.ndarray) -> np.ndarray:
    """(K, ...) hat functions on KNOTS[:-1] evaluated at rho (...); the last is 0 at KNOTS[-1]."""
    k = np.asarray(KNOTS)
    out = np.empty((len(k) - 1,) + rho.shape)
    for i in range(len(k) - 1):
        rising = np.clip((rho - k[i - 1]) / (k[i] - k[i - 1]), 0.0, 1.0) if i > 0 else np.ones_like(rho)
        falling = np.clip(1.0 - (rho - k[i]) / (k[i + 1] - k[i]), 0.0, 1.0)
        out[i] = np.where(rho < k[i], rising, falling)
    return out


def fit_tumor_layer(image: np.ndarray, box_px: np.ndarray) -> np.ndarray:
    """The tumor's projection in one view at t = 0: (H, W) float32, zero outside the fit region.

    image (H, W): the frame, gray levels; box_px (4,): the tumor's bounding box (u0, v0, u1, v1), px
    (detector pixels: u right, v down, origin at the top-left pixel's corner).
    """
    img = np.asarray(image)
    H, W = img.shape
    u0, v0, u1, v1 = (float(b) for b in box_px)
    cu, cv = 0.5 * (u0 + u1), 0.5 * (v0 + v1)
    ru, rv = max(0.5 * (u1 - u0), 1.0), max(0.5 * (v1 - v0), 1.0)
    j0, j1 = max(int(np.floor(cu - REGION * ru)), 0), min(int(np.ceil(cu + REGION * ru)), W)
    i0, i1 = max(int(np.floor(cv - REGION * rv)), 0), min(int(np.ceil(cv + REGION * rv)), H)
    out = np.zeros((H, W), np.float32)
    if i1 - i0 < 3 or j1 - j0 < 3:
        return out
    v, u = np.mgrid[i0:i1, j0:j1] + 0.5  # pixel centres
    rho = np.hypot((u - cu) / ru, (v - cv) / rv)
    basis = _radial_basis(rho)
    # Gradients (central differences, one-sided at the edges) of the image and of every
    # basis function, stacked: (K, 2 * h * w).
    g_image = np.stack(np.gradient(img[i0:i1, j0:j1].astype(np.float64))).reshape(-1)
    g_basis = np.stack(np.gradient(basis, axis=(1, 2)), axis=1).reshape(len(basis), -1)
    # Normal equations (K x K) by einsum: no BLAS threads (see twin.blas).
    gram = np.einsum("ij,kj->ik", g_basis, g_basis)
    gram[np.diag_indices_from(gram)] += 1e-9 * max(float(np.trace(gram)), 1e-12)
    coef = np.linalg.solve(gram, np.einsum("ij,j->i", g_basis, g_image))
    out[i0:i1, j0:j1] = np.tensordot(coef, basis, axes=1)
    return out


def split_layers(images: np.ndarray, boxes_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(tumor, anatomy), each (V, H, W) float32, of the views images (V, H, W) with the tumor
    boxes (V, 4): tumor = `fit_tumor_layer`, anatomy = image - tumor (so they sum to the image)."""
    imgs = np.asarray(images, np.float32)
    tumor = np.stack([fit_tumor_layer(imgs[k], boxes_px[k]) for k in range(len(imgs))])
    return tumor, imgs - tumor
