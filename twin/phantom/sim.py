"""The breathing phantom: a MuJoCo volumetric flex with an embedded tumor body.

Model: the tissue is one `flexcomp` of type direct (dim 3) over the tets of
twin.phantom.tetmesh, with MuJoCo's built-in linear elasticity (Young's modulus,
Poisson ratio, Rayleigh damping from [phantom]); the nodes on the bed are pinned.
Gravity is off: the rest shape is the shape on the bed, already settled. The
`discrete` integrator is the one MuJoCo 4 accepts with flex elasticity (implicit and
implicitfast are rejected), CG the faster solver here.

Drive: each free node is pulled toward its respiratory target X + a phi_a + c phi_c
(twin.phantom.motion) by a critically damped spring with velocity feed-forward,
f = m (w^2 (x* - x) + 2 w (v* - v)), w = 2 pi drive_hz, applied as generalized forces
on the node's slide joints (the distributed load of the breathing muscles and pleura).
Elasticity resists the deformation; what the nodes do is the ground truth.

Tumor: a rigid MuJoCo body with a free joint, mass of its mesh at 1050 kg/m^3 (soft
tissue), held by `connect` equality constraints to the eight nearest free nodes: a rigid
inclusion that follows the best rigid fit of the tissue around it. Its body frame sits
at its mass center, so the ground-truth center is the body position.

Every other surface (skin, organs, markers) is embedded in the tets with barycentric
coordinates and moves with the same physics. Each state also offers the lungs cut into
cells per tet with their density ratios (twin.phantom.parenchyma), built on first use.

State at any time: the simulation steps at its own timestep; `state_at(t)` steps up to
t and interpolates linearly between the two bracketing steps (positions; the tumor's
rotation by quaternion slerp), so every sensor gets the state at its own timestamp.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, replace

import mujoco
import numpy as np
import trimesh

from twin.breathing import Breathing, make_breathing, read_log, read_trace
from twin.config import LogBreathing, LujanBreathing, Scenario, TraceBreathing
from twin.geometry import slerp_matrix
from twin.groundtruth import SKIN_REGION_ABDOMEN, SKIN_REGION_CHEST
from twin.phantom import kept
from twin.phantom.anatomy import Anatomy, Torso, build_anatomy
from twin.phantom.drivers import (REGIONS, UPPER_CHEST_REGIONS, cardiac_beat, has_tumor_deviation, has_wall_lag,
                                  lag_series, region_gains, tumor_deviation, voigt_lagged)
from twin.phantom.motion import (CALIBRATION_DT_S, RespiratoryField, TumorTarget, cardiac_falloff, respiratory_field, skin_region_weights,
                                 tumor_local_weight)
from twin.phantom.parenchyma import LazyCells, Parenchyma
from twin.phantom.state import Mesh, PhantomState
from twin.phantom.tetmesh import Embedding, TetMesh, build_tetmesh, embed

GRID_SPACING_M = {"coarse": 0.065, "default": 0.05, "fine": 0.035}
TUMOR_DENSITY_KG_M3 = 1050.0
"""Soft tissue (ICRU Report 44: 1.04-1.06 g/cm^3)."""
TUMOR_ANCHOR_NODES = 8
CALIBRATION_STEPS = 60
"""Steps for a held mode to settle (at the default drive the tissue settles in about 30)."""
CALIBRATION_ROUNDS = 3
CALIBRATIONS_KEPT = 200
"""Drive calibrations kept on disk (twin.phantom.kept; a few hundred bytes each)."""
_CALIBRATION_CODE = ("sim.py", "motion.py", "tetmesh.py")
_CALIBRATION_LIBRARIES = ("mujoco", "numpy")
"""What a calibration is, besides its inputs: these modules' source and these versions."""
DRIVE_STABLE_W_DT = 2.0 * (np.sqrt(2.0) - 1.0)
"""Largest w dt at which the explicit critically damped drive is stable (see Phantom._check)."""
CARDIAC_ROUNDS = 2
"""Secant rounds that set the cardiac field's amplitude from its realized motion at the tumor."""
LOCAL_MARGIN_STEPS = 3000
"""The local modes' tables reach this many steps past the run (sensors may ask a little later)."""
MAX_DISPLACEMENT_M = 0.15
"""A node further than this from rest means the simulation has left physiology: diverged."""

# Landmark positions on the anterior skin: x as a fraction of the local half-width,
# y as a level of the torso (see Torso); the marker sits on the outward normal.
_LANDMARKS = {
    "sternum": (0.0, lambda t: t.y_diaphragm + 0.70 * (t.y_top - t.y_diaphragm)),
    "xiphoid": (0.0, lambda t: t.y_diaphragm + 0.04),
    "chest_left": (0.35, lambda t: t.y_chest),
    "chest_right": (-0.35, lambda t: t.y_chest),
    "epigastrium": (0.0, lambda t: t.y_diaphragm - 0.06),
    "umbilicus": (0.0, lambda t: t.y_abdomen),
    "abdomen_left": (0.35, lambda t: t.y_abdomen + 0.03),
    "abdomen_right": (-0.35, lambda t: t.y_abdomen + 0.03),
}


class SimulationError(RuntimeError):
    """The physics left its valid range (NaN, MuJoCo warning, runaway displacement)."""


def landmark_points(torso: Torso, names: list[str], offset_m: float) -> np.ndarray:
    """(M, 3) bed-frame points `offset_m` outside the skin at the named landmarks."""
    points = []
    for name in names:
        fx, level = _LANDMARKS[name]
        y = level(torso)
        x = fx * float(torso.half_width(y))
        z = float(torso.surface_z(x, y))
        eps = 1e-4
        dzdx = (torso.surface_z(x + eps, y) - torso.surface_z(x - eps, y)) / (2 * eps)
        dzdy = (torso.surface_z(x, y + eps) - torso.surface_z(x, y - eps)) / (2 * eps)
        normal = np.array([-dzdx, -dzdy, 1.0])
        points.append(np.array([x, y, z]) + offset_m * normal / np.linalg.norm(normal))
    return np.array(points).reshape(-1, 3)


def skin_regions(torso: Torso, skin: Mesh) -> np.ndarray:
    """(V,) int8: anterior chest (1), anterior abdomen (2), elsewhere (0)."""
    x, y, z = skin.vertices_m.T
    anterior = (z > 0.5 * torso.height(y)) & (np.abs(x) < 0.6 * torso.half_width(y))
    chest = anterior & (y > torso.y_diaphragm + 0.02) & (y < torso.y_top - 0.08)
    abdomen = anterior & (y > torso.y_bottom + 0.02) & (y < torso.y_diaphragm - 0.02)
    return np.where(chest, SKIN_REGION_CHEST, np.where(abdomen, SKIN_REGION_ABDOMEN, 0)).astype(np.int8)


def bed_mesh(torso: Torso) -> Mesh:
    """The treatment couch top, 5 cm thick, under the torso (bed frame)."""
    box = trimesh.creation.box(extents=[torso.width_m + 0.2, torso.length_m + 0.6, 0.05])
    box.apply_translation([0.0, 0.0, -0.025])
    return Mesh(vertices_m=np.asarray(box.vertices, float), faces=np.asarray(box.faces, np.int32))


def _mjcf(scenario: Scenario, tet: TetMesh, tumor: Mesh, anchors: np.ndarray, tumor_center: np.ndarray) -> str:
    ph = scenario.phantom
    points = " ".join(f"{v:.6f}" for v in tet.nodes_m.ravel())
    elements = " ".join(str(v) for v in tet.tets.ravel())
    pinned = " ".join(str(i) for i in np.flatnonzero(tet.pinned))
    mass = ph.density_kg_m3 * tet.volume_m3()
    tumor_trimesh = trimesh.Trimesh(tumor.vertices_m, tumor.faces, process=False)
    tumor_mass = TUMOR_DENSITY_KG_M3 * tumor_trimesh.volume
    inertia = np.diag(tumor_trimesh.moment_inertia) * TUMOR_DENSITY_KG_M3
    connects = "\n".join(
        f'<connect body1="tumor" body2="tissue_{i}" anchor="{" ".join(f"{v:.6f}" for v in tet.nodes_m[i] - tumor_center)}"/>'
        for i in anchors)
    return f"""<mujoco model="thorax">
  <option timestep="{ph.timestep_s}" integrator="discrete" solver="CG" gravity="0 0 0"/>
  <worldbody>
    <body name="tissue_parent">
      <flexcomp name="tissue" type="direct" dim="3" point="{points}" element="{elements}"
                mass="{mass:.6f}" radius="0.001">
        <elasticity young="{ph.young_kpa * 1e3:.3f}" poisson="{ph.poisson}" damping="{ph.damping_s}"/>
        <contact contype="0" conaffinity="0"/>
        <edge equality="false"/>
        <pin id="{pinned}"/>
      </flexcomp>
    </body>
    <body name="tumor" pos="{" ".join(f"{v:.17g}" for v in tumor_center)}">
      <freejoint name="tumor"/>
      <inertial pos="0 0 0" mass="{tumor_mass:.8f}" diaginertia="{" ".join(f"{v:.3e}" for v in inertia)}"/>
    </body>
  </worldbody>
  <equality>
{connects}
  </equality>
</mujoco>"""


class _Organs(Mapping[str, Mesh]):
    """The organ meshes of one state, each embedded on first access (a sensor that needs
    only the skin, or only the tumor, does not pay for the 25k vertices of all organs)."""

    def __init__(self, compute: Callable[[str], Mesh], names: list[str], tumor: Mesh):
        self._compute, self._names = compute, [*names, "tumor"]
        self._meshes: dict[str, Mesh] = {"tumor": tumor}

    def __getitem__(self, name: str) -> Mesh:
        if name not in self._meshes:
            if name not in self._names:
                raise KeyError(name)
            self._meshes[name] = self._compute(name)
        return self._meshes[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)


@dataclass(frozen=True)
class _Snapshot:
    t_s: float
    nodes_m: np.ndarray
    tumor_pos_m: np.ndarray
    tumor_quat_wxyz: np.ndarray


class Phantom:
    """One run's phantom: built from a scenario, stepped forward, queried for ground truth.

    All queries are in the world frame (origin at the tumor's rest center, the isocenter).
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator):
        """rng draws the tumor polytope and the breathing irregularity (independent child streams)."""
        self.scenario = scenario
        ph = scenario.phantom
        anatomy_rng, breathing_rng, local_rng = rng.spawn(3)
        self.anatomy: Anatomy = build_anatomy(ph, scenario.tumor, anatomy_rng)
        torso = self.anatomy.torso
        self.bed_shift_m = self.anatomy.tumor_center_m.copy()
        """Translation (3,): bed frame = world + bed_shift_m."""

        marker_names = list(scenario.markers.landmarks) if scenario.markers else []
        self.marker_radius_m = scenario.markers.diameter_mm / 2000.0 if scenario.markers else 0.0
        markers_bed = landmark_points(torso, marker_names, self.marker_radius_m)

        self._organ_names = [n for n in self.anatomy.organs if n != "tumor"]
        organ_points = [self.anatomy.organs[n].vertices_m for n in self._organ_names]
        carried = np.concatenate(organ_points + [markers_bed])
        bounds = np.array([carried.min(axis=0), carried.max(axis=0)])
        bounds[0, 2] = 0.0
        self.tet: TetMesh = build_tetmesh(torso.contains, bounds, GRID_SPACING_M[ph.resolution], carried)
        self._embeddings: dict[str, Embedding] = {n: embed(self.tet, p) for n, p in zip(self._organ_names, organ_points)}
        self._marker_embedding: Embedding = embed(self.tet, markers_bed)
        self._parenchyma: Parenchyma | None = None
        self.skin_region = skin_regions(torso, self.anatomy.organs["skin"])

        duration = scenario.scenario.duration_s
        trace_file = getattr(scenario.breathing, "trace_file", None) or getattr(scenario.breathing, "log_file", None)
        trace = scenario.resolve_path(trace_file) if trace_file else None
        self.breathing: Breathing = make_breathing(scenario.breathing, duration, breathing_rng, trace)
        self._log = read_log(trace) if isinstance(scenario.breathing, LogBreathing) else None
        """The clinical log (model = 'log'), whose tumor trajectory the tumor follows."""
        calibration = _calibration(scenario, trace)
        self.field: RespiratoryField = respiratory_field(scenario.breathing, self.anatomy, calibration,
                                                         None if self._log is None else self._log_target(calibration))
        self._abdomen_rise_m, self._chest_rise_m = self.field.abdomen_rise_m, self.field.chest_rise_m
        self._skin_embedding = embed(self.tet, self.anatomy.organs["skin"].vertices_m)

        self._tumor_body = self.anatomy.tumor_body
        free = np.flatnonzero(~self.tet.pinned)
        distance = np.linalg.norm(self.tet.nodes_m[free] - self.anatomy.tumor_center_m, axis=1)
        anchors = free[np.argsort(distance)[:TUMOR_ANCHOR_NODES]]
        self.mjcf = _mjcf(scenario, self.tet, self._tumor_body, anchors, self.anatomy.tumor_center_m)
        self.model = mujoco.MjModel.from_xml_string(self.mjcf)
        self.data = mujoco.MjData(self.model)
        self._bind(free)
        self._desired_target = self.field.target  # the asked tumor motion; _calibrate returns the commanded one
        self.field = self._calibrated(self.field)
        self._phi_a, self._phi_c = self.field.at(self.tet.nodes_m)
        steps = np.arange(int(np.ceil(duration / ph.timestep_s)) + 2) * ph.timestep_s
        self._drive_table = self._drive_at(steps)
        self._local_fields, self._local_table = self._local_modes(local_rng, steps.size + LOCAL_MARGIN_STEPS)
        mujoco.mj_resetData(self.model, self.data)
        self._previous = self._current = self._snapshot()

    @property
    def parenchyma(self) -> Parenchyma:
        """The lungs cut into cells per tet (built on first use: manifold3d cuts, ~1 s, kept on disk
        for later processes: twin.phantom.parenchyma.cut_lungs)."""
        if self._parenchyma is None:
            tet_index = {tuple(sorted(t)): k for k, t in enumerate(self.tet.tets.tolist())}

            def tets_of(embedding: Embedding) -> np.ndarray:
                return np.unique([tet_index[tuple(sorted(t))] for t in embedding.tet_nodes.tolist()])

            lung_names = [n for n in ("lung_left", "lung_right") if n in self.anatomy.organs]
            tumor_lung = "lung_right" if self.scenario.tumor.lobe.startswith("right") else "lung_left"
            nested = {"tumor": (tumor_lung, tets_of(embed(self.tet, self.anatomy.tumor_center_m[None])))}
            for name in self._organ_names:
                lung = next((n for n in lung_names if name.endswith("_" + n)), None)
                if lung is not None:
                    nested[name] = (lung, tets_of(self._embeddings[name]))
            self._parenchyma = Parenchyma(self.tet, {n: self.anatomy.organs[n] for n in lung_names}, nested)
        return self._parenchyma

    def _static_response(self, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tumor displacement (3,) and skin displacements (V, 3) with one mode's driver held
        at 1 until the tissue settles (from rest), m."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        target = phi[self._free].ravel()
        for _ in range(CALIBRATION_STEPS):
            d.qfrc_applied[self._free_dofs] = self._dof_mass * (self._kp * (target - d.qpos[self._free_dofs])
                                                                - self._kd * d.qvel[self._free_dofs])
            t_reached_s = d.time + m.opt.timestep
            mujoco.mj_step(m, d)
            self._check(t_reached_s, " of the drive calibration's static solve")
        snap = self._snapshot()
        skin = self._skin_embedding.apply(snap.nodes_m) - self.anatomy.organs["skin"].vertices_m
        return snap.tumor_pos_m - self.anatomy.tumor_center_m, skin

    def _calibrated(self, field: RespiratoryField) -> RespiratoryField:
        """`_calibrate(field)`, kept on disk for later processes (twin.phantom.kept: 1.1 s of a
        default phantom's 1.8 s build, 360 `mj_step`s) under a key of all that it reads: the
        MuJoCo model, the nodes and the drive's gains, the skin and its embedding and regions,
        the torso and tumor center, the field's amplitudes and the asked rises."""
        path = kept.kept_path("calibration", kept.code_digest(_CALIBRATION_CODE, _CALIBRATION_LIBRARIES),
                              self._calibration_key(field))
        found = kept.load_kept(path)
        if found is None:
            done = self._calibrate(field)
            found = done.target.per_abdomen_m, done.target.per_chest_m, done.abdomen_rise_m, done.chest_rise_m
            kept.keep(path, found, CALIBRATIONS_KEPT)
        per_abdomen_m, per_chest_m, abdomen_rise_m, chest_rise_m = found
        return replace(field, target=replace(field.target, per_abdomen_m=per_abdomen_m, per_chest_m=per_chest_m),
                       abdomen_rise_m=abdomen_rise_m, chest_rise_m=chest_rise_m)

    def _calibration_key(self, field: RespiratoryField) -> str:
        """sha256 of `_calibrate`'s inputs (arrays by dtype, shape and bytes; numbers by exact repr)."""
        digest = hashlib.sha256(self.mjcf.encode())
        skin = self.anatomy.organs["skin"].vertices_m
        for array in (self.tet.nodes_m, self._free, self._free_dofs, self._dof_mass, skin, self.skin_region,
                      self._skin_embedding.tet_nodes, self._skin_embedding.weights, self.anatomy.tumor_center_m,
                      field.target.per_abdomen_m, field.target.per_chest_m):
            array = np.ascontiguousarray(array)
            digest.update(repr((array.dtype.str, array.shape)).encode())
            digest.update(array.tobytes())
        digest.update(repr((self.anatomy.torso, field.target.loop_b_m, field.diaphragm_m, field.abdomen_rise_m,
                            field.chest_rise_m, self._abdomen_rise_m, self._chest_rise_m, self._kp, self._kd,
                            self._tumor_qpos, CALIBRATION_STEPS, CALIBRATION_ROUNDS)).encode())
        return digest.hexdigest()

    def _calibrate(self, field: RespiratoryField) -> RespiratoryField:
        """Pre-compensate the drive for the elastic resistance of the tissue.

        The tissue is linear and the breathing slow next to the drive, so the realized
        motion is a fixed linear response to the commanded field. Each mode (abdomen,
        chest) is held statically and the tumor's realized displacement measured; the
        commanded tumor motion is corrected by secant steps x' = x + (desired - realized) / g,
        g the incremental gain of each component (the first step assumes g = 0.8), over
        CALIBRATION_ROUNDS rounds. The skin amplitudes are rescaled so that the largest
        rise of the anterior chest and abdomen with both drivers at 1 is the asked one.
        """
        desired = field.target
        chest = self.skin_region == SKIN_REGION_CHEST
        abdomen = self.skin_region == SKIN_REGION_ABDOMEN
        history: list[tuple[np.ndarray, np.ndarray]] = []  # (commanded, realized), both modes stacked
        for _ in range(CALIBRATION_ROUNDS):
            phi_a, phi_c = field.at(self.tet.nodes_m)
            tumor_a, skin_a = self._static_response(phi_a)
            tumor_c, skin_c = self._static_response(phi_c)
            commanded = np.r_[field.target.per_abdomen_m, field.target.per_chest_m]
            realized = np.r_[tumor_a, tumor_c]
            gain = np.full(6, 0.8)
            if history:
                d_cmd, d_out = commanded - history[-1][0], realized - history[-1][1]
                moved = np.abs(d_cmd) > 1e-6
                gain[moved] = np.clip(d_out[moved] / d_cmd[moved], 0.3, 1.5)
            history.append((commanded, realized))
            update = commanded + (np.r_[desired.per_abdomen_m, desired.per_chest_m] - realized) / gain
            both = skin_a[:, 2] + skin_c[:, 2]
            field = replace(
                field, target=replace(field.target, per_abdomen_m=update[:3], per_chest_m=update[3:]),
                abdomen_rise_m=_rescale(field.abdomen_rise_m, self._abdomen_rise_m, both[abdomen].max(initial=0.0)),
                chest_rise_m=_rescale(field.chest_rise_m, self._chest_rise_m, both[chest].max(initial=0.0)))
        return field

    def _log_tumor_m(self, t_s: np.ndarray) -> np.ndarray:
        """(3, T) the logged tumor displacement at times t_s (linear interpolation), world axes, m."""
        return np.stack([np.interp(t_s, self._log["time_s"], self._log[f"tumor_{axis}_mm"]) / 1000.0 for axis in "xyz"])

    def _log_target(self, calibration) -> TumorTarget:
        """The compartments' share of a logged tumor motion: the least-squares fit of the log on
        the drivers, log ~ a T_a + c T_c + const (the diaphragm moves as the log's typical breath);
        the rest of the log is the tumor's own motion (_local_modes)."""
        a, c, _ = calibration
        t = np.arange(a.size) * CALIBRATION_DT_S
        log = self._log_tumor_m(t).T
        design = np.c_[a, c, np.ones_like(a)] if np.ptp(c - a) > 1e-9 else np.c_[a, np.ones_like(a)]
        coef = np.linalg.lstsq(design, log, rcond=None)[0]
        return TumorTarget(per_abdomen_m=coef[0], per_chest_m=coef[1] if design.shape[1] == 3 else np.zeros(3))

    def _local_modes(self, rng: np.random.Generator, steps: int) -> tuple[np.ndarray, np.ndarray]:
        """The motion beyond the two compartments (twin.phantom.drivers) as extra drive modes:
        fields (M, 3 F) over the free nodes' dofs and a table (2 M, steps) of each mode's
        coefficient and its rate per step. M = 0 when the scenario asks none (the drive is
        then the compartments' alone, as it always was)."""
        cfg, dt = self.scenario.breathing, self.scenario.phantom.timestep_s
        nodes, free = self.tet.nodes_m, self._free
        tumor_rng, heart_rng, skin_rng = rng.spawn(3)
        pad = int(round(cfg.period_s / 4.0 / dt))  # the loop's look both ways (P/8), with room
        t_s = (np.arange(-pad, steps + pad)) * dt
        inner = slice(pad, pad + steps)
        a, c = self.breathing.abdomen(t_s), self.breathing.chest(t_s)
        fields, coefficients = [], []
        lag_rng, tumor_rng = tumor_rng.spawn(2)
        lag = lag_series(cfg, t_s, lag_rng) if self._log is None else np.zeros(t_s.size)
        weight = tumor_local_weight(nodes, self.anatomy.tumor_center_m)
        if self._log is not None:
            desired = self._desired_target
            deviation = (self._log_tumor_m(t_s[inner]) - np.outer(desired.per_abdomen_m, a[inner])
                         - np.outer(desired.per_chest_m, c[inner]))
        elif has_tumor_deviation(cfg):
            deviation = tumor_deviation(cfg, t_s, a, c, lag, self._desired_target.per_abdomen_m,
                                        self._desired_target.loop_b_m, tumor_rng)[:, inner]
        if self._log is not None or has_tumor_deviation(cfg):
            axes = [np.outer(weight, np.eye(3)[i]) for i in range(3)]
            probe_m = 0.01  # held at 1 cm per axis (a metre would leave physiology)
            gain = np.stack([self._static_response(probe_m * axis)[0] / probe_m for axis in axes], axis=1)
            command = np.linalg.solve(gain, deviation)
            fields += [axis[free].ravel() for axis in axes]
            coefficients += list(command)
        if self._log is None and has_wall_lag(cfg):  # the tumor leads: the abdominal wall lags it through the element
            wall = voigt_lagged(cfg, t_s, a, np.maximum(-lag, 0.0))[inner]
            fields.append(self.field.wall_at(nodes, weight)[free].ravel())
            coefficients.append(wall - a[inner])
        if any(getattr(cfg, "cardiac_mm", ())):
            beat = cardiac_beat(heart_rng, t_s[inner], cfg.heart_rate_bpm, cfg.heart_rate_cv)
            falloff = cardiac_falloff(nodes, self.anatomy.organs["heart"])
            desired = np.asarray(cfg.cardiac_mm) / 1000.0
            scale = desired / float(cardiac_falloff(self.anatomy.tumor_center_m[None], self.anatomy.organs["heart"])[0])
            for _ in range(CARDIAC_ROUNDS):  # per-axis secant on the realized peak-to-peak at the tumor
                realized = np.abs(self._static_response(np.outer(falloff, scale))[0])
                scale = np.where(realized > 1e-9, scale * desired / np.maximum(realized, 1e-12), scale)
            fields.append(np.outer(falloff, scale)[free].ravel())
            coefficients.append(beat)
        upper_chest = getattr(self.breathing._pattern, "upper_chest", None)
        if cfg.skin_regional_cv > 0.0 or upper_chest is not None:
            gains = region_gains(cfg, t_s[inner], skin_rng)
            weights = skin_region_weights(self.anatomy.torso, nodes)
            chest = np.tile(c[inner], (REGIONS, 1))
            if upper_chest is not None:  # a log's third channel drives the upper chest
                chest[list(UPPER_CHEST_REGIONS)] = upper_chest.value(t_s[inner])
            for region in range(REGIONS):
                for phi, coefficient in ((self._phi_a, (gains[region] - 1.0) * a[inner]),
                                         (self._phi_c, gains[region] * chest[region] - c[inner])):
                    fields.append((weights[region][:, None] * phi)[free].ravel())
                    coefficients.append(coefficient)
        if not fields:
            return np.zeros((0, 3 * free.size)), np.zeros((0, steps))
        coefficients = np.asarray(coefficients)
        return np.asarray(fields), np.concatenate([coefficients, np.gradient(coefficients, dt, axis=1)])

    def _bind(self, free: np.ndarray) -> None:
        m = self.model
        vert_body = m.flex_vertbodyid[m.flex_vertadr[0]: m.flex_vertadr[0] + m.flex_vertnum[0]]
        self._free = free
        self._free_dofs = (m.body_dofadr[vert_body[free]][:, None] + np.arange(3)).ravel()
        self._dof_mass = np.repeat(m.body_mass[vert_body[free]], 3)
        joint = m.joint("tumor")
        self._tumor_qpos = int(joint.qposadr[0])
        w = 2.0 * np.pi * self.scenario.phantom.drive_hz
        self._kp, self._kd = w * w, 2.0 * w

    def _snapshot(self) -> _Snapshot:
        d = self.data
        nodes = self.tet.nodes_m.copy()
        nodes[self._free] += d.qpos[self._free_dofs].reshape(-1, 3)
        q = d.qpos[self._tumor_qpos: self._tumor_qpos + 7]
        return _Snapshot(float(d.time), nodes, q[:3].copy(), q[3:].copy())

    @property
    def time_s(self) -> float:
        return float(self.data.time)

    def _drive_at(self, t_s: np.ndarray) -> np.ndarray:
        """(4, N): abdomen, chest drivers and their time derivatives (central differences)."""
        b, h = self.breathing, 1e-3
        return np.stack([b.abdomen(t_s), b.chest(t_s),
                         (b.abdomen(t_s + h) - b.abdomen(t_s - h)) / (2 * h),
                         (b.chest(t_s + h) - b.chest(t_s - h)) / (2 * h)])

    def step(self) -> None:
        """One physics step with the breathing drive applied at the current time."""
        m, d = self.model, self.data
        k = int(round(d.time / m.opt.timestep))
        if k >= self._drive_table.shape[1]:  # past the scenario's duration: extend the table
            steps = np.arange(self._drive_table.shape[1], 2 * k + 2) * m.opt.timestep
            self._drive_table = np.concatenate([self._drive_table, self._drive_at(steps)], axis=1)
        a, c, da, dc = self._drive_table[:, k]
        free = self._free
        x_err = (a * self._phi_a[free] + c * self._phi_c[free]).ravel() - d.qpos[self._free_dofs]
        v_err = (da * self._phi_a[free] + dc * self._phi_c[free]).ravel() - d.qvel[self._free_dofs]
        if len(self._local_fields):  # held at the last value past the table (LOCAL_MARGIN_STEPS beyond the run)
            column = self._local_table[:, min(k, self._local_table.shape[1] - 1)]
            modes = len(self._local_fields)
            x_err += column[:modes] @ self._local_fields
            v_err += column[modes:] @ self._local_fields
        d.qfrc_applied[self._free_dofs] = self._dof_mass * (self._kp * x_err + self._kd * v_err)
        t_reached_s = d.time + m.opt.timestep
        mujoco.mj_step(m, d)
        self._check(t_reached_s)

    def _check(self, t_reached_s: float, stage: str = "") -> None:
        """Raise SimulationError if the step that was to reach t_reached_s failed. MuJoCo resets
        its data (time included) on a bad qpos/qvel/qacc, so the time is the step's, not d.time."""
        d = self.data
        warned = [mujoco.mjtWarning(i).name for i in range(len(d.warning)) if d.warning[i].number > 0]
        runaway = not np.all(np.isfinite(d.qpos)) or np.abs(d.qpos[self._free_dofs]).max() > MAX_DISPLACEMENT_M
        if warned or runaway:
            ph = self.scenario.phantom
            what = ", ".join(warned) if warned else "non-finite or runaway node positions"
            # Elasticity sits in MuJoCo's M+K solve (an ill-conditioned one warns about inertia).
            # The drive is explicit: semi-implicit Euler on x'' = -w^2 x - 2w x' is stable only
            # for h = w dt <= 2 (sqrt 2 - 1) = 0.83 (det 1 - 2h, trace 2 - 2h - h^2 of its update).
            if not warned and 2 * np.pi * ph.drive_hz * ph.timestep_s > DRIVE_STABLE_W_DT:
                cause = f"phantom.drive_hz = {ph.drive_hz} too high for phantom.timestep_s = {ph.timestep_s}"
            else:
                cause = f"phantom.young_kpa = {ph.young_kpa} too stiff for phantom.timestep_s = {ph.timestep_s}"
            raise SimulationError(f"simulation diverged at t = {t_reached_s:.3f} s{stage} ({what}); likely {cause}: "
                                  "lower it or the timestep")

    def advance_to(self, t_s: float) -> None:
        """Step until the simulation time reaches t_s (time never goes back)."""
        if t_s < self._previous.t_s - 1e-9:
            raise ValueError(f"state_at({t_s}) is before the simulation's last step ({self._previous.t_s}); time only moves forward")
        while self.data.time < t_s - 1e-9:
            self._previous = self._current
            self.step()
            self._current = self._snapshot()

    def state_at(self, t_s: float) -> PhantomState:
        """Exact ground truth at t_s, world frame."""
        self.advance_to(t_s)
        p, c = self._previous, self._current
        w = 0.0 if c.t_s == p.t_s else float(np.clip((t_s - p.t_s) / (c.t_s - p.t_s), 0.0, 1.0))
        nodes = (1 - w) * p.nodes_m + w * c.nodes_m
        tumor_pos = (1 - w) * p.tumor_pos_m + w * c.tumor_pos_m
        R = slerp_matrix(p.tumor_quat_wxyz, c.tumor_quat_wxyz, w)

        shift = -self.bed_shift_m
        world_from_body = np.eye(4)
        world_from_body[:3, :3] = R
        world_from_body[:3, 3] = tumor_pos + shift
        tumor = Mesh(self._tumor_body.vertices_m @ R.T + world_from_body[:3, 3], self._tumor_body.faces)
        organs = _Organs(lambda name: Mesh(self._embeddings[name].apply(nodes) + shift, self.anatomy.organs[name].faces),
                         self._organ_names, tumor)
        t = np.array(t_s)
        return PhantomState(
            t_s=float(t_s), organs=organs, tumor_world_from_body=world_from_body,
            tumor_center_m=world_from_body[:3, 3].copy(),
            marker_centers_m=self._marker_embedding.apply(nodes) + shift,
            marker_radius_m=self.marker_radius_m,
            driver_abdomen=float(self.breathing.abdomen(t)), driver_chest=float(self.breathing.chest(t)),
            phase=int(self.breathing.phase(t)),
            lung_cells=LazyCells(lambda: self.parenchyma.at(nodes, shift), ["lung_left", "lung_right"]))

    def bed(self) -> Mesh:
        """The couch top, world frame."""
        mesh = bed_mesh(self.anatomy.torso)
        return Mesh(mesh.vertices_m - self.bed_shift_m, mesh.faces)


def _rescale(commanded: float, desired: float, realized: float) -> float:
    """Commanded amplitude that turns the realized one into the desired one (linear response)."""
    if desired == 0.0 or realized <= 1e-6:
        return commanded
    return commanded * desired / realized


def check_motion(scenario: Scenario, rng: np.random.Generator) -> None:
    """Raise ScenarioError if the scenario asks a tumor motion the phantom cannot give (a loop
    wider than a trace's asymmetric breaths allow, a tumor where the diaphragm moves nothing):
    the anatomy and the drive's tumor target alone, in well under a second, so a run refuses
    such a scenario before it starts (twin.run.runner), as the scenario file's own checks do.
    rng: the stream the Phantom gets (its first child draws the anatomy, as Phantom's does)."""
    # The trees do not move the tumor (and draw nothing from rng): left out, they cost ~1 s.
    anatomy = build_anatomy(scenario.phantom.model_copy(update={"lung_trees": False}), scenario.tumor, rng.spawn(1)[0])
    if isinstance(scenario.breathing, LogBreathing):
        return
    trace_file = getattr(scenario.breathing, "trace_file", None)
    respiratory_field(scenario.breathing, anatomy, _calibration(scenario, scenario.resolve_path(trace_file)
                                                                if trace_file else None))


def _calibration(scenario: Scenario, trace) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nominal drivers over whole cycles, on which the tumor's loop and AP are solved:
    four regular Lujan cycles, or the whole trace for trace scenarios."""
    cfg = scenario.breathing
    if not isinstance(cfg, LogBreathing):
        cfg = cfg.model_copy(update={"breath_holds": (), "coughs": ()})
    if isinstance(cfg, LogBreathing):
        duration = float(read_log(trace)["time_s"][-1])
        breathing = make_breathing(cfg, duration, np.random.default_rng(0), trace)
        t = np.arange(0.0, duration, CALIBRATION_DT_S)
    elif isinstance(cfg, TraceBreathing):
        t_trace, _ = read_trace(trace)
        breathing = make_breathing(cfg, float(t_trace[-1]), np.random.default_rng(0), trace)
        t = np.arange(0.0, t_trace[-1], CALIBRATION_DT_S)
    else:
        shared = cfg.model_dump(include=set(LujanBreathing.model_fields) - {"model", "chest_ratio_cv"})
        regular = LujanBreathing(**shared)
        breathing = make_breathing(regular, 4 * cfg.period_s, np.random.default_rng(0))
        t = np.arange(0.0, 4 * cfg.period_s, CALIBRATION_DT_S)
    return breathing.abdomen(t), breathing.chest(t), breathing.phase(t)
