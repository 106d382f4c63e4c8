"""Procedural thoracoabdominal anatomy at rest (end-exhale), in the bed frame.

Bed frame: origin on the bed surface under the torso's midline and mid-length, axes as
world (x patient left, y superior, z anterior). The torso lies supine, its back on the
bed (z = 0). The world frame is the bed frame shifted so that the tumor's rest center
is the origin (the isocenter is placed at the target, as in treatment).

Shapes (a phantom shaped after the atlas, not an atlas): the torso cross-section is the
upper half of a superellipse |x/a|^p + (z/b)^p = 1 on a flat back; the thorax is the upper
55 % of the torso. Inside it, `Thorax` defines the organs implicitly: the rib cage's inner
wall (a superellipse section that narrows toward the inlet), two diaphragm domes (the right
higher, falling into the costophrenic recesses), the vertebral column (T1-T12, L1-L5 bodies
growing inferiorly) and the heart (an ellipsoid, apex anterior-inferior-left, on the central
tendon). Each lung and the liver is the star-shaped surface of its inside test (an icosphere
whose vertices are moved to the test's boundary by bisection: closed and manifold by
construction); the ribs (12 pairs, sloping down anteriorly), costal cartilage, sternum and
clavicles are tubes along the cage's outside, the diaphragm and scapulae thin plates. Each
source is cited beside its constant. Organs are disjoint closed meshes with outward normals
inside the skin, except the tumor, which lies inside its lung (tests check all of it).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np
import trimesh

from twin.config import PhantomConfig, ScenarioError, TumorConfig
from twin.phantom import kept
from twin.phantom.state import Mesh

SUPERELLIPSE_P = 2.6
"""Cross-section exponent: 2 is an ellipse; a torso is boxier (fit by eye to adult CT)."""
THORAX_FRACTION = 0.55
"""Fraction of the torso length above the diaphragm dome."""


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass(frozen=True)
class Torso:
    """The torso's outer shape, in the bed frame (m)."""

    length_m: float
    width_m: float
    depth_m: float

    @property
    def y_bottom(self) -> float:
        return -self.length_m / 2

    @property
    def y_top(self) -> float:
        return self.length_m / 2

    @property
    def y_diaphragm(self) -> float:
        """SI level of the diaphragm dome's apex at rest."""
        return self.y_top - THORAX_FRACTION * self.length_m

    @property
    def y_chest(self) -> float:
        """SI level where the chest rises most (mid-sternum)."""
        return self.y_diaphragm + 0.45 * (self.y_top - self.y_diaphragm)

    @property
    def y_abdomen(self) -> float:
        """SI level where the abdomen rises most (near the umbilicus)."""
        return self.y_bottom + 0.45 * (self.y_diaphragm - self.y_bottom)

    def half_width(self, y: np.ndarray) -> np.ndarray:
        """Semi-axis a(y) of the cross-section, m: the abdomen is 7 % narrower than the chest."""
        s = _smoothstep((np.asarray(y) - self.y_diaphragm + 0.06) / 0.12)
        return self.width_m / 2 * (0.93 + 0.07 * s)

    def height(self, y: np.ndarray) -> np.ndarray:
        """Semi-axis b(y): torso depth at the midline, m; the abdomen is 12 % lower, the
        shoulders slope down over the last 8 cm."""
        y = np.asarray(y)
        s = _smoothstep((y - self.y_diaphragm + 0.06) / 0.12)
        shoulders = 1.0 - 0.2 * _smoothstep((y - (self.y_top - 0.08)) / 0.08)
        return self.depth_m * (0.88 + 0.12 * s) * shoulders

    def surface_z(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Anterior skin height above the bed at (x, y), m (0 outside the cross-section)."""
        a, b = self.half_width(y), self.height(y)
        r = np.clip(1.0 - np.abs(np.asarray(x) / a) ** SUPERELLIPSE_P, 0.0, None)
        return b * r ** (1.0 / SUPERELLIPSE_P)

    def contains(self, points: np.ndarray) -> np.ndarray:
        """(N,) bool: points (N, 3) inside the torso."""
        x, y, z = points.T
        inside_y = (y >= self.y_bottom) & (y <= self.y_top)
        return inside_y & (z >= 0.0) & (z <= self.surface_z(x, y)) & (np.abs(x) <= self.half_width(y))

    def skin_mesh(self, spacing_m: float = 0.01, n_arc: int = 96, n_bottom: int = 24) -> Mesh:
        """The closed body surface: rings of the cross-section along y, fan caps at both ends."""
        ys = np.linspace(self.y_bottom, self.y_top, int(round(self.length_m / spacing_m)) + 1)
        theta = np.linspace(0.0, np.pi, n_arc)
        c, s = np.cos(theta), np.sin(theta)
        arc_x = np.sign(c) * np.abs(c) ** (2.0 / SUPERELLIPSE_P)
        arc_z = np.abs(s) ** (2.0 / SUPERELLIPSE_P)
        bottom_x = np.linspace(-1.0, 1.0, n_bottom + 2)[1:-1]
        ring_x = np.r_[arc_x, bottom_x]  # counter-clockwise seen from +y: over the top, back along the bed
        ring_z = np.r_[arc_z, np.zeros(n_bottom)]
        n_ring = len(ring_x)
        rings = []
        for y in ys:
            a, b = float(self.half_width(y)), float(self.height(y))
            rings.append(np.c_[a * ring_x, np.full(n_ring, y), b * ring_z])
        vertices = np.concatenate(rings)
        faces = []
        j = np.arange(n_ring)
        jn = (j + 1) % n_ring
        for i in range(len(ys) - 1):
            lo, hi = i * n_ring, (i + 1) * n_ring
            faces.append(np.c_[lo + j, lo + jn, hi + j])
            faces.append(np.c_[lo + jn, hi + jn, hi + j])
        centers = []
        for end, (y, ring0) in enumerate(((ys[0], 0), (ys[-1], (len(ys) - 1) * n_ring))):
            center_index = len(vertices) + end
            centers.append([0.0, y, float(self.height(y)) / 3.0])
            fan = np.c_[ring0 + j, np.full(n_ring, center_index), ring0 + jn]
            faces.append(fan if end == 0 else fan[:, ::-1])
        vertices = np.concatenate([vertices, np.array(centers)])
        return _oriented(vertices, np.concatenate(faces))


def _oriented(vertices: np.ndarray, faces: np.ndarray) -> Mesh:
    """A Mesh with outward normals (flips all faces if the signed volume is negative)."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if mesh.volume < 0:
        faces = faces[:, ::-1]
    return Mesh(vertices_m=np.asarray(vertices, dtype=np.float64), faces=np.ascontiguousarray(faces, dtype=np.int32))


# -- the thorax: a cage, domes, a mediastinum; organs as star-shaped surfaces ------------------
#
# Reference torso of the default PhantomConfig (340 mm wide, 230 mm deep, thorax 286 mm from the
# right dome to the shoulders): the lengths below are for it and scale with each patient's torso
# (x with the width, z with the depth, y with the thorax length).

REF_HALF_WIDTH_M, REF_DEPTH_M, REF_THORAX_M = 0.17, 0.23, 0.286

CAGE_EXPONENT = 2.2
"""Cross-section exponent of the rib cage's inner wall (2 would be an ellipse): the cage is
"flattened antero-posteriorly" and broad below (Joshua et al. 2014, Anat J Africa 3:346, citing
Datta 1994); 2.2 is fit by eye, as SUPERELLIPSE_P."""
WALL_LATERAL_M, WALL_POSTERIOR_M, WALL_ANTERIOR_M = 0.032, 0.045, 0.028
"""Skin to the cage's inner wall (pleura) at the reference torso, m: laterally and anteriorly
the chest wall's soft tissue and ribs (2-3 cm), posteriorly the paraspinal muscles and the
vertebrae's posterior elements (a phantom choice)."""
INLET_TAPER = 0.55
"""The cage narrows from its widest level (just above the domes) to the thoracic inlet, where it
is this fraction narrower ("narrow above and broad below": Joshua et al. 2014)."""
PLEURA_GAP_M = 0.003
"""Gap kept between each organ and its neighbour (pleura, pericardium), m: meshes stay disjoint."""
DOME_DIFFERENCE_M = 0.018
"""The left dome lies below the right one by this much: 0.9-2.2 cm on 72 normal chest radiographs
(Mishra et al., Eur J Biomed Pharm Sci, "Relative position of right and left hemidiaphragms"),
1.5-3 cm in radiology teaching (radiologycases.my, "Elevated hemidiaphragm")."""
DOME_DROP_M = {"lateral": 0.05, "anterior": 0.03, "posterior": 0.055}
"""How far each dome falls from its apex to the cage wall, m (reference torso): the lungs' bases
follow the domes, and the costophrenic recesses reach below the domes' contours, deepest
posteriorly (radiologymasterclass.co.uk, chest anatomy: "the lowest portion of the lungs ... lie in
the posterior costophrenic recesses, below the level of the contours of the hemidiaphragms").
The depths are a phantom choice in that order."""
DIAPHRAGM_THICKNESS_M = 0.005
"""Muscle sheet of the diaphragm, m (a phantom choice; it has soft-tissue attenuation, so the X-ray
sees the lung-abdomen boundary, not the sheet)."""
HEART_AXES_M = (0.0625, 0.039, 0.031)
"""Semi-axes of the heart (base-apex, transverse, antero-posterior), m: 12.5 x 7.75 x 6.25 cm
(Human Body Construction, "The Heart", chestofbooks.com; 10-11 x 7-10 x 6 cm in gpnotebook's "Heart
(anatomy)")."""
HEART_APEX_DIRECTION = (0.62, -0.50, 0.60)
"""Base-to-apex direction of the heart (x left, y superior, z anterior): "its apex pointing forward
and to the left", resting on the central tendon of the diaphragm (same source); the mix of the
three is a phantom choice."""
VERTEBRA_NOMINAL_MM = {
    "height": np.r_[np.linspace(15.0, 23.0, 12), np.linspace(25.0, 28.0, 5)],
    "width": np.r_[np.linspace(28.0, 42.0, 12), np.linspace(43.0, 50.0, 5)],
    "depth": np.r_[np.linspace(16.0, 29.0, 12), np.linspace(30.0, 35.0, 5)],
    "disc": np.r_[np.full(12, 5.0), np.full(5, 10.0)],
}
"""Vertebral bodies T1-T12 then L1-L5, mm, before the stack is scaled to the torso: sizes grow from
T1 to L4 (vertebral volumes grow from T1 to L4: droracle.ai, "vertebral body size"); lumbar bodies
20-30 mm high, 30-35 mm deep, 40-50 mm wide (spinebase.org, "Vertebral body dimensions"); the
thoracic values and the discs (5 mm thoracic, 10 mm lumbar) are a phantom choice."""
RIB_DROP_LEVELS = 3.0
"""How many vertebral levels a rib falls from its head toward the anterior midline (the anterior end
is lower than the posterior end: pump-handle motion, questionai "Pump handle movement"); the true
ribs' bony ends lie ~2 levels below their heads. 3 puts the sternum's top (the jugular notch) at the
T2-T3 level (lmrtboard.examzify, "jugular notch ... T2-T3 interspace") and the second costal notch
(the sternal angle) near the T4/T5 disc (ganfyd, "Angle of Louis"). The right dome, set by the
torso (THORAX_FRACTION), then lies at the anterior end of the 8th-9th rib, lower than on an erect
inspiratory radiograph (the 6th: Taylor & Francis, doi 10.3109/9781420004632-10): the phantom's
thorax is long."""
RIB_DROP_EXPONENT = 1.8
"""The drop grows as (arc fraction)^1.8 from the head: the posterior shaft runs nearly level, the
anterior shaft falls (a phantom choice that gives the crossing of posterior and anterior ribs of a
frontal chest radiograph)."""
RIB_DROP_GROWTH = 0.25
"""Below the 6th rib the ribs grow more oblique: rib k's drop (at the anterior midline, where its
cartilage heads) is RIB_DROP_LEVELS x (1 + 0.25 (k - 6)), so that the costal margin (the ends of
ribs 8-10) lies well below the xiphoid, as in the atlas (a phantom choice of the rate)."""
RIB_END_FRACTION = (0.50, 0.52, 0.55, 0.58, 0.62, 0.68, 0.74, 0.84, 0.90, 0.95, None, None)
"""Where each rib's bone ends anteriorly, as |x| over the cage's half-width (ribs 1-7 then go on as
costal cartilage to the sternum, 8-10 to the cartilage above; 11-12 float, ending at the angles of
RIB_FLOATING_END_RAD). The cartilages lengthen downward: "the lower six ribs ... require them, if
they have costal cartilages, to extend them for relatively longer" (pharmacy-notebook, ribs)."""
RIB_FLOATING_END_RAD = {11: -0.15, 12: -0.65}
"""Angle about the cage's center (0 lateral, -pi/2 posterior) where the floating ribs end."""
RIB_SEMI_AXES_M = (0.0035, 0.006)
"""Rib shaft cross-section (radial, along the body axis), m: a flattened ellipse (a phantom choice;
mid-shaft ribs are ~12 mm high, ~7 mm thick)."""


@dataclass(frozen=True)
class Lung:
    """A lung's placement frame: center and half-extents of its mesh's bounding box, bed frame, m."""

    center_m: np.ndarray
    semi_axes_m: np.ndarray


# Lobe centers as fractions of the lung's bounding box (x lateral-out, y, z): lower lobes are
# posterior-inferior (above the dome's back), upper lobes superior, the right middle lobe
# anterior, at the level of the heart.
_LOBE_FRACTIONS = {
    "lower": np.array([0.15, -0.36, -0.40]),
    "upper": np.array([0.05, 0.40, 0.0]),
    "middle": np.array([0.20, -0.10, 0.38]),
}


@dataclass(frozen=True)
class Anatomy:
    """Rest anatomy in the bed frame: torso, organ meshes, tumor mesh and center."""

    torso: Torso
    organs: dict[str, Mesh]
    lungs: dict[str, Lung]
    tumor_center_m: np.ndarray
    """(3,) rest mass center of the tumor, bed frame, m (the isocenter)."""
    tumor_body: Mesh
    """The tumor in its own body frame (origin at its mass center, axes as world at rest)."""


class Thorax:
    """The implicit thorax of one torso: the cage's inner wall, the domes, the spine, the heart.

    Every length scales with the torso against the reference torso (module constants). All
    functions take and return bed-frame coordinates in m, vectorized over points."""

    def __init__(self, torso: Torso):
        self.torso = torso
        self.sx = torso.width_m / 2 / REF_HALF_WIDTH_M
        self.sz = torso.depth_m / REF_DEPTH_M
        self.sy = (torso.y_top - torso.y_diaphragm) / REF_THORAX_M
        self.y_dome_right = torso.y_diaphragm
        self.y_dome_left = torso.y_diaphragm - DOME_DIFFERENCE_M * self.sy
        self.y_widest = torso.y_diaphragm + 0.03 * self.sy
        self.y_inlet = torso.y_top - 0.012 * self.sy
        ref = self.cage(np.array([self.y_widest]))
        self.A0, self.B0, self.zc0 = (float(v[0]) for v in ref)
        self.vertebrae = self._vertebrae()
        self.heart_center_m, self.heart_R = self._heart_pose()

    # the cage's inner wall
    def cage(self, y: np.ndarray):
        """(A, B, zc): half-width, half-depth and center height of the cage's inner wall at levels y."""
        t = self.torso
        y = np.asarray(y, float)
        a, b = t.half_width(y), t.height(y)
        z_post, z_ant = WALL_POSTERIOR_M * self.sz, b - WALL_ANTERIOR_M * self.sz
        u = np.clip((y - self.y_widest) / (self.y_inlet - self.y_widest), 0.0, 1.0) ** 2
        A = (a - WALL_LATERAL_M * self.sx) * (1.0 - INLET_TAPER * u)
        B = (z_ant - z_post) / 2 * (1.0 - 0.45 * u)
        return A, B, z_ant - B

    def cage_level(self, x, y, z, grow_m: float = 0.0) -> np.ndarray:
        """< 1 inside the cage's inner wall grown by grow_m (negative: shrunk)."""
        A, B, zc = self.cage(y)
        return (np.abs(x) / (A + grow_m)) ** CAGE_EXPONENT + (np.abs(z - zc) / (B + grow_m)) ** CAGE_EXPONENT

    def cage_point(self, theta: np.ndarray, y: np.ndarray, grow_m: float, side: float) -> np.ndarray:
        """(N, 3) points of the cage's wall grown by grow_m, at angles theta (0 lateral, +pi/2
        anterior, -pi/2 posterior) on side +1 (left) or -1 (right), at levels y."""
        A, B, zc = self.cage(y)
        c, s = np.cos(theta), np.sin(theta)
        e = 2.0 / CAGE_EXPONENT
        return np.c_[side * (A + grow_m) * np.abs(c) ** e, y, zc + (B + grow_m) * np.sign(s) * np.abs(s) ** e]

    # the domes
    def dome_y(self, x, z) -> np.ndarray:
        """SI level of the diaphragm's upper (pleural) surface at (x, z): the smooth maximum of the
        two domes, each a paraboloid falling to the cage wall by DOME_DROP_M."""
        z_apex = self.zc0 + 0.1 * self.B0
        dz = (z - z_apex) / self.B0
        drop_z = np.where(dz < 0, DOME_DROP_M["posterior"] / 1.1 ** 2, DOME_DROP_M["anterior"] / 0.9 ** 2) * dz ** 2
        domes = []
        for y_apex, sign in ((self.y_dome_right, -1.0), (self.y_dome_left, 1.0)):
            dx = (x - sign * 0.45 * self.A0) / (0.55 * self.A0)
            domes.append(y_apex - self.sy * (DOME_DROP_M["lateral"] * dx ** 2 + drop_z))
        a, b = domes
        return (a + b) / 2 + np.sqrt(((a - b) / 2) ** 2 + (0.004 * self.sy) ** 2)

    # the spine
    def _vertebrae(self) -> list[tuple[float, float, float, float, float]]:
        """(y_center, height, width, depth, z_center) of T1..T12, L1..L5, m: the thoracic stack
        from the inlet to 5 cm below the right dome, the lumbar stack from there to the pelvis."""
        t = self.torso
        nominal = {k: v / 1000.0 for k, v in VERTEBRA_NOMINAL_MM.items()}
        y_tl = t.y_diaphragm - 0.05 * self.sy
        out, top = [], t.y_top - 0.015 * self.sy
        for levels, bottom in ((range(0, 12), y_tl), (range(12, 17), t.y_bottom + 0.015)):
            levels = list(levels)
            length = sum(nominal["height"][i] + nominal["disc"][i] for i in levels)
            k = (top - bottom) / length
            for i in levels:
                h, d = nominal["height"][i] * k, nominal["disc"][i] * k
                depth = nominal["depth"][i] * min(self.sz, 1.2)
                z_back = WALL_POSTERIOR_M * self.sz + 0.002
                out.append((top - d / 2 - h / 2, h, nominal["width"][i] * min(self.sx, 1.2), depth, z_back + depth / 2))
                top -= h + d
        return out

    def spine_reach(self, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(half-width, front z, center z) of the vertebral column at levels y (interpolated)."""
        v = np.array(self.vertebrae)
        order = np.argsort(v[:, 0])
        yc = v[order, 0]
        hw = np.interp(y, yc, v[order, 2] / 2)
        zc = np.interp(y, yc, v[order, 4])
        return hw, zc + np.interp(y, yc, v[order, 3] / 2), zc

    # the heart
    def _heart_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Center and rotation (columns: the heart's axes) of the heart, its lowest point on the
        central tendon (PLEURA_GAP_M above the dome surface)."""
        apex = np.array(HEART_APEX_DIRECTION) / np.linalg.norm(HEART_APEX_DIRECTION)
        transverse = np.cross([0.0, 0.0, 1.0], apex)
        transverse /= np.linalg.norm(transverse)
        R = np.c_[apex, transverse, np.cross(apex, transverse)]
        center = np.array([0.022 * self.sx, 0.0, self.zc0 + 0.22 * self.B0])
        unit = trimesh.creation.icosphere(subdivisions=3).vertices
        surface = (unit * self.heart_axes_m) @ R.T + center
        clearance = np.min(surface[:, 1] - self.dome_y(surface[:, 0], surface[:, 2]))
        center[1] += PLEURA_GAP_M - clearance
        return center, R

    @property
    def heart_axes_m(self) -> np.ndarray:
        return np.array(HEART_AXES_M) * np.cbrt(self.sx * self.sy * self.sz)

    def heart_level(self, p: np.ndarray, grow_m: float = 0.0) -> np.ndarray:
        """< 1 inside the heart's ellipsoid grown by grow_m."""
        local = (p - self.heart_center_m) @ self.heart_R
        return np.sum((local / (self.heart_axes_m + grow_m)) ** 2, axis=1)

    # inside tests of the organs
    def in_lung(self, p: np.ndarray, side: float) -> np.ndarray:
        """(N,) bool: inside the `side` lung (-1 right, +1 left): in the cage minus the pleura, above
        the dome, below the apex's cap, lateral to the mediastinum (heart, great vessels, spine)."""
        x, y, z = p.T
        g = PLEURA_GAP_M
        inside = (side * x > 0.012 * self.sx) & (self.cage_level(x, y, z, -g) < 1.0)
        inside &= y > self.dome_y(x, z) + g
        r2 = ((x - side * 0.42 * self.A0) / self.sx) ** 2 + ((z - (self.zc0 - 0.15 * self.B0)) / self.sz) ** 2
        inside &= y < self.y_inlet - 10.0 * r2 / self.sy
        inside &= self.heart_level(p, 0.006) > 1.0
        hw, front, _ = self.spine_reach(y)
        aorta = np.where(side > 0, 0.022 * self.sx, 0.008 * self.sx)  # the descending aorta runs left of the spine
        inside &= ~((np.abs(x) < hw + aorta + g) & (z < front + 0.008 * self.sz))
        rib_necks = (np.abs(x) < hw + 0.035 * self.sx) & (z < (WALL_POSTERIOR_M + 0.014) * self.sz)
        inside &= ~rib_necks
        above_heart = y > self.heart_center_m[1]
        great_vessels = (((x - 0.004 * self.sx) / (0.026 * self.sx)) ** 2
                         + ((z - self.zc0) / (0.75 * self.B0)) ** 2 < 1.0)
        return inside & ~(above_heart & great_vessels)

    def in_liver(self, p: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the liver: under the diaphragm sheet, in the cage (the abdominal wall
        below it), above its inferior border (low on the right, rising to the left lobe's tip
        under the left dome), in front of the spine."""
        x, y, z = p.T
        g = PLEURA_GAP_M
        inside = y < self.dome_y(x, z) - 3 * g - DIAPHRAGM_THICKNESS_M  # one gap more: the sheet's chords
        inside &= self.cage_level(x, y, z, -g) < 1.0
        f = np.clip((x + self.A0) / (1.45 * self.A0), 0.0, 1.0)
        inside &= y > self.y_dome_right - self.sy * (0.16 - 0.13 * f)
        inside &= x < 0.45 * self.A0
        hw, front, _ = self.spine_reach(y)
        inside &= ~((np.abs(x) < hw + 0.015 * self.sx) & (z < front + 0.012 * self.sz))
        return inside


def _star_surface(inside, center: np.ndarray, subdivisions: int, r_max_m: float = 0.4,
                  step_m: float = 0.002) -> Mesh:
    """The closed surface of a region star-shaped about `center`: each vertex of an icosphere moved
    along its direction to the first boundary of `inside` ((N, 3) -> (N,) bool), found by marching
    at step_m then bisecting; closed and manifold by construction (the icosphere's faces)."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    d = np.asarray(sphere.vertices)
    steps = np.arange(1, int(r_max_m / step_m) + 1) * step_m
    ok = inside((center + d[:, None, :] * steps[None, :, None]).reshape(-1, 3)).reshape(len(d), len(steps))
    if not inside(center[None])[0]:
        raise ValueError(f"star surface: its center {center} is not inside the region")
    first_out = np.where(~ok.all(axis=1), np.argmin(ok, axis=1), len(steps) - 1)
    lo = np.where(first_out > 0, steps[np.maximum(first_out - 1, 0)], 0.0)
    hi = steps[first_out]
    for _ in range(18):
        mid = (lo + hi) / 2
        is_in = inside(center + d * mid[:, None])
        lo, hi = np.where(is_in, mid, lo), np.where(is_in, hi, mid)
    return _oriented(center + d * lo[:, None], np.asarray(sphere.faces))


def _slab(boundary_r, n_rings: int, n_azimuth: int, top, bottom) -> Mesh:
    """A closed plate over a planar domain star-shaped about (0, 0) of the (u, v) plane: boundary_r
    (phi (M,) -> (M,) radius), top and bottom ((u, v) -> (N, 3) points) its two faces."""
    phi = np.linspace(0.0, 2 * np.pi, n_azimuth, endpoint=False)
    r = boundary_r(phi)
    rho = np.arange(1, n_rings + 1) / n_rings
    u = (rho[:, None] * r[None] * np.cos(phi)[None]).ravel()
    v = (rho[:, None] * r[None] * np.sin(phi)[None]).ravel()
    u, v = np.r_[0.0, u], np.r_[0.0, v]
    layers = [top(u, v), bottom(u, v)]
    vertices = np.concatenate(layers)
    n_layer = len(u)
    faces = []
    j = np.arange(n_azimuth)
    jn = (j + 1) % n_azimuth
    for layer, flip in ((0, False), (n_layer, True)):
        rows = [layer + 1 + k * n_azimuth for k in range(n_rings)]
        tri = [np.c_[np.full(n_azimuth, layer), rows[0] + jn, rows[0] + j]]
        for k in range(n_rings - 1):
            tri.append(np.c_[rows[k] + j, rows[k] + jn, rows[k + 1] + j])
            tri.append(np.c_[rows[k] + jn, rows[k + 1] + jn, rows[k + 1] + j])
        tri = np.concatenate(tri)
        faces.append(tri[:, ::-1] if flip else tri)
    outer_rim = 1 + (n_rings - 1) * n_azimuth
    inner_rim = n_layer + outer_rim
    faces.append(np.c_[outer_rim + j, outer_rim + jn, inner_rim + j])
    faces.append(np.c_[outer_rim + jn, inner_rim + jn, inner_rim + j])
    return _oriented(vertices, np.concatenate(faces))


def _tube(path: np.ndarray, semi_axes_m, n_around: int = 8, up=(0.0, 1.0, 0.0)) -> Mesh:
    """A closed tube along a polyline (N, 3), capped at both ends: an elliptical cross-section of
    semi-axes (across the path in the plane normal to `up`, along `up`), constant or (N, 2)."""
    tangent = np.gradient(path, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.cross(tangent, np.asarray(up, float))
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    binormal = np.cross(tangent, normal)
    axes = np.broadcast_to(np.asarray(semi_axes_m, float), (len(path), 2))
    angle = np.linspace(0.0, 2 * np.pi, n_around, endpoint=False)
    ring = (np.cos(angle)[None, :, None] * (axes[:, :1, None] * normal[:, None])
            + np.sin(angle)[None, :, None] * (axes[:, 1:, None] * binormal[:, None]))
    vertices = (path[:, None] + ring).reshape(-1, 3)
    j = np.arange(n_around)
    jn = (j + 1) % n_around
    faces = []
    for i in range(len(path) - 1):
        lo, hi = i * n_around, (i + 1) * n_around
        faces.append(np.c_[lo + j, hi + j, lo + jn])
        faces.append(np.c_[lo + jn, hi + j, hi + jn])
    ends = len(vertices)
    vertices = np.r_[vertices, path[[0, -1]]]
    last = (len(path) - 1) * n_around
    faces.append(np.c_[np.full(n_around, ends), j, jn])
    faces.append(np.c_[np.full(n_around, ends + 1), last + jn, last + j])
    return _oriented(vertices, np.concatenate(faces))


def _union(meshes: list[Mesh]) -> Mesh:
    """Disjoint closed meshes as one mesh (still closed)."""
    offsets = np.cumsum([0] + [len(m.vertices_m) for m in meshes[:-1]])
    return Mesh(
        vertices_m=np.concatenate([m.vertices_m for m in meshes]),
        faces=np.concatenate([m.faces + o for m, o in zip(meshes, offsets)]).astype(np.int32),
    )


def _spine(th: Thorax) -> Mesh:
    """T1-T12 and L1-L5 as elliptic cylinders, growing inferiorly, with the discs as gaps."""
    bodies = []
    for y, h, w, d, z in th.vertebrae:
        cyl = trimesh.creation.cylinder(radius=1.0, height=h, sections=16)
        cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        v = np.asarray(cyl.vertices) * [w / 2, 1.0, d / 2] + [0.0, y, z]
        bodies.append(_oriented(v, np.asarray(cyl.faces)))
    return _union(bodies)


def _sternum_profile(th: Thorax, y_top: float, y_bottom: float):
    """Half-width and thickness (m) along the sternum at levels y (manubrium wide, body narrow,
    xiphoid small); centerline z just inside the anterior chest wall."""
    L = y_top - y_bottom

    def profile(y):
        s = (y_top - y) / L  # 0 at the jugular notch, 1 at the xiphoid's tip
        half_w = np.interp(s, [0.0, 0.25, 0.30, 0.82, 0.85, 1.0], [0.026, 0.015, 0.014, 0.015, 0.009, 0.005]) * th.sx
        thick = np.interp(s, [0.0, 0.3, 0.82, 1.0], [0.012, 0.010, 0.010, 0.005]) * th.sz
        _, B, zc = th.cage(y)
        return half_w, thick, zc + B + PLEURA_GAP_M + thick / 2

    return profile


def _ribs_and_cartilage(th: Thorax) -> tuple[Mesh, Mesh, Mesh]:
    """12 pairs of ribs along the cage's outside, each from its vertebra's side back and around to
    its anterior end RIB_DROP_LEVELS levels lower; costal cartilage of ribs 1-7 to the sternum and
    of 8-10 to the cartilage above; the sternum. Returns (ribs, cartilage, sternum)."""
    g, (ra, rb) = PLEURA_GAP_M, (np.array(RIB_SEMI_AXES_M) * th.sz)
    grow = g + ra  # the rib's centerline: just outside the pleura
    level = np.mean([v[1] for v in th.vertebrae[:12]]) + 0.005 * th.sy
    ribs, cartilages, ends = [], [], {}
    theta0 = -np.pi / 2 + 0.30
    for k in range(1, 13):
        yc, h, w, d, zv = th.vertebrae[k - 1]
        y_head = yc + 0.25 * h
        frac = RIB_END_FRACTION[k - 1]
        theta_end = (RIB_FLOATING_END_RAD[k] if frac is None
                     else float(np.arccos(frac ** (CAGE_EXPONENT / 2))))
        n = max(12, int(40 * (theta_end - theta0) / np.pi))
        theta = np.linspace(theta0, theta_end, n)
        s = (theta - theta0) / (np.pi - 0.30)
        drop_levels = RIB_DROP_LEVELS * (1.0 + RIB_DROP_GROWTH * max(0, k - 6))
        y = y_head - drop_levels * level * s ** RIB_DROP_EXPONENT
        semi = (ra, rb) if 2 <= k <= 10 else (0.8 * ra + 0.2 * rb,) * 2
        for side in (-1.0, 1.0):
            shaft = th.cage_point(theta, y, grow, side)
            head = np.array([side * (w / 2 + max(semi) + 0.004), y_head, zv - 0.4 * d])
            neck = head + (shaft[0] - head) * np.linspace(0.0, 1.0, 5)[:-1, None]
            ribs.append(_tube(np.r_[neck, shaft], semi))
            ends[(k, side)] = (theta_end, float(y[-1]))
    # the sternum: from the first cartilage's notch to the xiphoid's tip
    y_notch_1 = ends[(1, 1.0)][1]
    y_top = y_notch_1 + 0.020 * th.sy
    y_xs = ends[(7, 1.0)][1] + 0.025 * th.sy
    y_bottom = y_xs - 0.035 * th.sy
    profile = _sternum_profile(th, y_top, y_bottom)
    ys = np.linspace(y_top, y_bottom, 24)
    half_w, thick, zs = profile(ys)
    path = np.c_[np.zeros_like(ys), ys, zs]
    sternum = _tube(path, np.c_[half_w, thick / 2], n_around=12, up=(0.0, 0.0, 1.0))
    rc = 0.005 * th.sz
    cart_paths = {}
    for k in range(1, 11):
        for side in (-1.0, 1.0):
            theta_end, y_end = ends[(k, side)]
            if k <= 7:
                y_target = y_notch_1 + (y_xs - y_notch_1) * (k - 1) / 6
                hw = float(profile(np.array([y_target]))[0][0])
                x_target = hw + rc + 0.004
            else:
                prev = cart_paths[(k - 1, side)]  # from its bony end (lateral) to its medial end
                x_prev = np.abs(prev[::-1, 0])
                x_target = x_prev[0] + 0.45 * (x_prev[-1] - x_prev[0])
                y_prev = float(np.interp(x_target, x_prev, prev[::-1, 1]))
                y_target = y_prev - (2 * rc + 0.004)
            A = th.cage(np.array([y_target]))[0]
            frac = min(0.999, x_target / float(A[0] + grow))
            theta_t = float(np.arccos(frac ** (CAGE_EXPONENT / 2)))
            # start 10 mm from the bone's end (a costochondral gap: the two tubes' end caps tilt apart)
            grid = theta_end + np.linspace(0.0, 0.3, 61)
            p0 = th.cage_point(np.array([theta_end]), np.array([y_end]), grow, side)[0]
            far = np.linalg.norm(th.cage_point(grid, np.full(61, y_end), grow, side) - p0, axis=1) >= 0.010
            theta = np.linspace(grid[np.argmax(far)], theta_t, 10)
            y = np.linspace(y_end, y_target, 10)
            p = th.cage_point(theta, y, grow, side)
            cart_paths[(k, side)] = p
            cartilages.append(_tube(p, rc))
    return _union(ribs), _union(cartilages), sternum


def _clavicles(th: Thorax, sternum: Mesh) -> Mesh:
    """S-shaped tubes from the manubrium's upper corners to the acromion: the medial two thirds
    convex forward, the lateral third concave forward (a phantom of the textbook S), kept in front
    of the cage and under the skin."""
    t = th.torso
    top = sternum.vertices_m[np.argmax(sternum.vertices_m[:, 1])]
    y0 = float(sternum.vertices_m[:, 1].max()) - 0.004 * th.sy
    x0 = float(np.abs(sternum.vertices_m[sternum.vertices_m[:, 1] > y0 - 0.01, 0]).max()) + 0.004
    r = 0.0065 * th.sz
    meshes = []
    for side in (-1.0, 1.0):
        s = np.linspace(0.0, 1.0, 30)
        x = side * (x0 + (float(t.half_width(y0)) - 0.045 * th.sx - x0) * s)
        y = y0 + 0.02 * th.sy * s
        A, B, zc = th.cage(y)
        front = zc + B * np.clip(1 - (np.abs(x) / A) ** CAGE_EXPONENT, 0, 1) ** (1 / CAGE_EXPONENT)
        z = top[2] + 0.004 - 0.05 * th.sz * s ** 2 + 0.010 * th.sz * np.sin(2 * np.pi * s)
        z = np.maximum(z, np.where(np.abs(x) < A, front + r + 0.006, 0.0))
        z = np.minimum(z, t.surface_z(x, y) - r - 0.012)
        meshes.append(_tube(np.c_[x, y, z], r))
    return _union(meshes)


def _scapulae(th: Thorax) -> Mesh:
    """Thin triangular plates behind the ribs of levels 2-7, from the medial border near the
    spine to the glenoid at the shoulder (a phantom: flat, 5 mm)."""
    t = th.torso
    v = th.vertebrae
    y2, y7 = v[1][0], v[6][0]
    plates = []
    for side in (-1.0, 1.0):
        corners = np.array([[side * 0.075 * th.sx, y2 + 0.01 * th.sy, 0.014 * th.sz],
                            [side * 0.085 * th.sx, y7 - 0.01 * th.sy, 0.014 * th.sz],
                            [side * (float(t.half_width(y2)) - 0.035 * th.sx), y2 - 0.005 * th.sy, 0.045 * th.sz]])
        c = corners.mean(axis=0)
        e1 = corners[0] - c
        e1 /= np.linalg.norm(e1)
        normal = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        normal /= np.linalg.norm(normal)
        e2 = np.cross(normal, e1)
        uv = (corners - c) @ np.c_[e1, e2]

        def boundary(phi, uv=uv):
            d = np.c_[np.cos(phi), np.sin(phi)]
            best = np.full(len(phi), np.inf)
            for a, b in ((uv[0], uv[1]), (uv[1], uv[2]), (uv[2], uv[0])):
                e = b - a
                den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
                with np.errstate(divide="ignore", invalid="ignore"):
                    tt = (a[0] * (-e[1]) - a[1] * (-e[0])) / den
                    ss = (d[:, 0] * a[1] - d[:, 1] * a[0]) / den
                hit = (tt > 0) & (ss >= -1e-9) & (ss <= 1 + 1e-9)
                best = np.where(hit, np.minimum(best, tt), best)
            return best

        half = 0.0025 * th.sz

        def face(sign, c=c, e1=e1, e2=e2, normal=normal):
            return lambda u, w: c + u[:, None] * e1 + w[:, None] * e2 + sign * half * normal

        plates.append(_slab(boundary, 6, 24, face(1.0), face(-1.0)))
    return _union(plates)


def _diaphragm(th: Thorax) -> Mesh:
    """The diaphragm's muscle sheet under both domes: a plate of DIAPHRAGM_THICKNESS_M whose upper
    face lies PLEURA_GAP_M under the dome surface, over the cage's section in front of the spine."""
    y_low = th.y_dome_right - 0.12 * th.sy
    A, B, zc = (float(v[0]) for v in th.cage(np.array([y_low])))
    _, front, _ = th.spine_reach(np.array([th.y_dome_right]))
    z0 = zc + 0.25 * B
    g = PLEURA_GAP_M

    def boundary(phi):
        r = np.full(len(phi), 0.3)
        lo, hi = np.zeros(len(phi)), r
        for _ in range(30):
            mid = (lo + hi) / 2
            x, z = mid * np.cos(phi), z0 + mid * np.sin(phi)
            ok = ((np.abs(x) / (A - 2 * g)) ** CAGE_EXPONENT + (np.abs(z - zc) / (B - 2 * g)) ** CAGE_EXPONENT < 1.0)
            ok &= ~((np.abs(x) < 0.04 * th.sx) & (z < float(front[0]) + 0.01 * th.sz))
            lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        return lo

    def face(offset):
        return lambda u, v: np.c_[u, th.dome_y(u, z0 + v) - g - offset, z0 + v]

    return _slab(boundary, 14, 48, face(0.0), face(DIAPHRAGM_THICKNESS_M))


def _lungs(th: Thorax) -> tuple[dict[str, Mesh], dict[str, Lung]]:
    meshes, lungs = {}, {}
    for name, side in (("lung_right", -1.0), ("lung_left", 1.0)):
        center = np.array([side * 0.55 * th.A0, th.y_dome_right + 0.11 * th.sy, th.zc0 - 0.1 * th.B0])
        mesh = _star_surface(lambda p, side=side: th.in_lung(p, side), center, subdivisions=4)
        lo, hi = mesh.vertices_m.min(axis=0), mesh.vertices_m.max(axis=0)
        meshes[name] = mesh
        lungs[name] = Lung((lo + hi) / 2, (hi - lo) / 2)
    return meshes, lungs


def _signed_distance_m(mesh: Mesh, points_m: np.ndarray) -> np.ndarray:
    """(N,) signed distance of points to a closed mesh, m (negative inside)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices_m.astype(np.float32)),
                        o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    return scene.compute_signed_distance(o3d.core.Tensor(points_m.astype(np.float32))).numpy().astype(np.float64)


def tumor_mesh(cfg: TumorConfig, rng: np.random.Generator) -> Mesh:
    """The tumor in its body frame (origin at its mass center), volume of a sphere of radius_mm."""
    radius = cfg.radius_mm / 1000.0
    if cfg.shape == "spheroid":
        sphere = trimesh.creation.icosphere(subdivisions=3)
        mesh = trimesh.Trimesh(sphere.vertices * [1.15, 1.0, 0.87], sphere.faces)
    else:
        # An irregular convex polytope: hull of 40 directions at random radii in [0.6, 1.2].
        directions = rng.standard_normal((40, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        mesh = trimesh.convex.convex_hull(directions * rng.uniform(0.6, 1.2, (40, 1)))
    mesh.apply_scale(radius * (4.0 / 3.0 * np.pi / mesh.volume) ** (1.0 / 3.0))
    mesh.apply_translation(-mesh.center_mass)
    return _oriented(mesh.vertices, mesh.faces)


ANATOMY_CACHE_SIZE = 8
"""Anatomies kept per process (a few MB each)."""
_BUILT: OrderedDict[str, tuple[Anatomy, dict]] = OrderedDict()
_BUILD_LOCK = threading.RLock()   # re-entered: an anatomy with trees builds on the one without

ANATOMIES_KEPT = 200
"""Anatomies kept on disk (1-2 MB each); beyond it the least recently used go."""

_CODE = ("anatomy.py", "lung_trees.py", "state.py")
_LIBRARIES = ("numpy", "scipy", "trimesh", "manifold3d", "numba")
"""What a build is, besides its configs and rng state: these modules' source and these versions."""


def build_anatomy(phantom: PhantomConfig, tumor: TumorConfig, rng: np.random.Generator) -> Anatomy:
    """All rest meshes in the bed frame; ScenarioError if the tumor does not fit its lung (3 mm
    margin, checked on the lung's mesh).

    Built once per process for the same configs and rng state (the points of a sweep, a scene run
    twice, share one build, most of it the lung trees' growth): the meshes' arrays are read-only,
    and a cached anatomy leaves rng where the build would have. An anatomy with lung trees is the
    one without them (the same draws: the trees draw nothing) plus the trees, so a run's motion
    check (twin.phantom.sim.check_motion, without trees) and its phantom share the first part.
    Builds are also kept on disk for later processes (twin.phantom.kept, ~3 s of a default
    run's set-up), under a key of the configs, the rng state, this package's anatomy code and the
    libraries' versions, so a changed build never loads an old one."""
    key = json.dumps([phantom.model_dump(mode="json"), tumor.model_dump(mode="json"), rng.bit_generator.state],
                     sort_keys=True, default=str)
    with _BUILD_LOCK:  # one build at a time: threads asking for the same anatomy wait for it
        if key not in _BUILT:
            path = kept.kept_path("anatomy", kept.code_digest(_CODE, _LIBRARIES), key)
            built = kept.load_kept(path)
            if built is None:
                built = _build_anatomy(phantom, tumor, rng), rng.bit_generator.state
                kept.keep(path, built, ANATOMIES_KEPT)
            anatomy = built[0]
            for mesh in (*anatomy.organs.values(), anatomy.tumor_body):
                mesh.vertices_m.flags.writeable = False
                mesh.faces.flags.writeable = False
            anatomy.tumor_center_m.flags.writeable = False
            _BUILT[key] = built
            while len(_BUILT) > ANATOMY_CACHE_SIZE:
                _BUILT.popitem(last=False)
        anatomy, after = _BUILT[key]
        _BUILT.move_to_end(key)
    rng.bit_generator.state = after
    return replace(anatomy, organs=dict(anatomy.organs), lungs=dict(anatomy.lungs))


def _build_anatomy(phantom: PhantomConfig, tumor: TumorConfig, rng: np.random.Generator) -> Anatomy:
    """build_anatomy's work."""
    if phantom.lung_trees:
        return _with_lung_trees(build_anatomy(phantom.model_copy(update={"lung_trees": False}), tumor, rng))
    torso = Torso(phantom.length_mm / 1000, phantom.width_mm / 1000, phantom.depth_mm / 1000)
    th = Thorax(torso)
    organs = {"skin": torso.skin_mesh()}
    lung_meshes, lungs = _lungs(th)
    organs.update(lung_meshes)
    unit = trimesh.creation.icosphere(subdivisions=3)
    organs["heart"] = _oriented((np.asarray(unit.vertices) * th.heart_axes_m) @ th.heart_R.T + th.heart_center_m,
                                np.asarray(unit.faces))
    organs["diaphragm"] = _diaphragm(th)
    organs["liver"] = _star_surface(
        th.in_liver, np.array([-0.5 * th.A0, th.y_dome_right - 0.07 * th.sy, th.zc0 + 0.1 * th.B0]), subdivisions=4)
    organs["spine"] = _spine(th)
    organs["ribs"], organs["costal_cartilage"], organs["sternum"] = _ribs_and_cartilage(th)
    organs["clavicles"] = _clavicles(th, organs["sternum"])
    organs["scapulae"] = _scapulae(th)

    side, lobe = ("lung_right" if tumor.lobe.startswith("right") else "lung_left"), tumor.lobe.split("_")[1]
    lung = lungs[side]
    outward = np.array([np.sign(lung.center_m[0]), 1.0, 1.0])
    center = lung.center_m + _LOBE_FRACTIONS[lobe] * outward * lung.semi_axes_m + np.array(tumor.offset_mm) / 1000
    body = tumor_mesh(tumor, rng)
    moved = body.vertices_m + center
    if np.any(_signed_distance_m(organs[side], moved) > -0.003):
        raise ScenarioError(
            f"tumor: a {tumor.radius_mm} mm tumor at offset_mm = {list(tumor.offset_mm)} in the {tumor.lobe} "
            f"lobe reaches outside the {side.split('_')[1]} lung (3 mm margin); use a smaller radius_mm or offset")
    organs["tumor"] = Mesh(vertices_m=moved, faces=body.faces)
    return Anatomy(torso=torso, organs=organs, lungs=lungs, tumor_center_m=center, tumor_body=body)


def _with_lung_trees(anatomy: Anatomy) -> Anatomy:
    """The anatomy with its lungs' trees (twin.phantom.lung_trees) before the tumor, the organs'
    order of a build that grows them."""
    from twin.phantom.lung_trees import build_lung_trees, mediastinum_landmarks

    organs = {name: mesh for name, mesh in anatomy.organs.items() if name != "tumor"}
    landmarks = mediastinum_landmarks({n: organs[n] for n in anatomy.lungs}, organs["heart"], anatomy.torso.y_top)
    radius = float(np.linalg.norm(anatomy.tumor_body.vertices_m, axis=1).max())
    organs.update(build_lung_trees(organs, landmarks, anatomy.tumor_center_m, radius))
    organs["tumor"] = anatomy.organs["tumor"]
    return replace(anatomy, organs=organs, lungs=dict(anatomy.lungs))
