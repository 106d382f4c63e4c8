"""Two virtual Kinect v2 depth cameras beside the bed, rendered from the phantom's ground truth.

Model (the surface paper's acquisition, "Point Cloud Acquisition System"): Kinect v2 units
on both sides of the bed, each at 30 Hz with its own clock (offset and jitter: the
paper's cameras run on two computers and are synchronized only approximately). Each
frame is rendered from the PhantomState at that frame's own timestamp.

Rendering: pyrender offscreen (EGL when there is no DISPLAY, chosen by twin.headless at
`import twin`; set PYOPENGL_PLATFORM before importing twin to choose another), one
renderer for the whole rig, created once. Per frame only the skin's vertex buffer is
rewritten and the marker spheres moved. One segmentation
pass per frame gives the exact z-depth at each pixel center (multisampling is off in
pyrender's segmentation pass; its colour pass would report the depth of an MSAA
sub-sample, 0.375 px off the pixel center) and the label of what each pixel sees. The
color image is deferred-shaded from the labels: albedo(label) x (ambient + (1 - ambient)
cos(incidence)), the illuminator being at the camera; the calibration plate's checker
texture comes from one extra textured pass in calibration captures only.

Frames, units, conventions (DESIGN.md): cameras are OpenCV (x right, y down, z forward);
poses are `world_from_cam` (4, 4), m. pyrender cameras look down -z with y up: the
renderer's camera pose is world_from_cam @ CV_FROM_GL. Pixels and projection are
twin.camera's (centers at integers, u = fx x/z + cx, v = fy y/z + cy). Depth is metric
z-depth along the optical axis, float32, 0 where nothing (or nothing valid) is seen.

Observation and truth are kept apart (as twin.sensors.xray's XrayFrame and XrayTruth):
`KinectRig.render` gives the clean `KinectFrame` (the ideal sensor: exact depth, no range
limits; t_s, depth, color: all a pipeline may read) and its `KinectTruth` (what each pixel
sees and its incidence angle: model knowledge, never in a pipeline's hands). `KinectRig.corrupt`
applies the device's imperfections (twin.sensors.tof_noise) to the frame with an explicit
Generator, taking the truth as the corruption's input (per-material infrared reflectance,
angle-dependent noise, multipath); `capture` does both and returns the observation only.

Use in a run (the phantom's time only moves forward, so sensors are rendered in time order):

    rig = KinectRig.from_phantom(cfg, phantom)              # ScenarioError if a unit sees no skin
    times = frame_times(cfg, duration_s, rng_clock)         # (C, T)
    for t, camera, k in schedule(times):
        frame = rig.capture(phantom.state_at(t), camera, rng[camera])   # render + corrupt: a KinectFrame

    clean, truth = rig.render(state, camera)                # or the two steps apart
    frame = rig.corrupt(clean, truth, rng[camera])          # the truth is the corruption's input only

`KinectConfig` (with `LookAt`) is the scenario's [kinect] table; twin.config imports it
(this module stays light at import: pyrender, OpenCV and trimesh load on first use).
"""

from __future__ import annotations

import functools
import weakref
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Annotated, Literal, Protocol

import numpy as np
from pydantic import Field, model_validator

from twin.camera import Intrinsics
from twin.geometry import look_at, transform_points
from twin.schema import Frozen, ScenarioError
from twin.sensors import tof_kernels, tof_noise
from twin.sensors.tof_noise import Illuminator, ToFNoiseConfig, valid_box

if TYPE_CHECKING:  # twin.phantom imports twin.config, which imports this module's configs
    from twin.phantom.state import Mesh, PhantomState

# --- configuration (scenario table [kinect]) ----------------------------------------------------

Vec3 = tuple[float, float, float]
Effect = Literal["axial", "lateral", "flying_pixels", "invalid", "interference", "multipath", "quantize", "color"]
ALL_EFFECTS: tuple[Effect, ...] = ("axial", "lateral", "flying_pixels", "invalid", "interference",
                                   "multipath", "quantize", "color")


class LookAt(Frozen):
    """A sensor pose: where it stands and the point it looks at (any pose can be written so)."""

    eye_mm: Vec3
    """Center of the sensor's optics, mm, in `frame`."""
    target_mm: Vec3
    """A point on the optical axis in front of the sensor, mm, in `frame`."""
    up: Vec3 = (0.0, 0.0, 1.0)
    """Direction (in `frame`) that appears upward in the image; must not be along the view."""
    frame: Literal["bed", "world"] = "bed"
    """bed: origin on the couch under the torso's midline and mid-length (the sensors stand by
    the couch and follow it); world: the isocenter frame (origin at the tumor's rest center)."""

    @model_validator(mode="after")
    def _not_degenerate(self) -> LookAt:
        view = np.subtract(self.target_mm, self.eye_mm)
        if np.linalg.norm(view) < 1.0:
            raise ValueError("target_mm must differ from eye_mm")
        up = np.asarray(self.up, float)
        along = np.linalg.norm(np.cross(view, up)) < 1e-6 * np.linalg.norm(view) * np.linalg.norm(up)
        if np.linalg.norm(up) == 0 or along:
            raise ValueError(f"up = {list(self.up)} is along the view direction (or zero)")
        return self

    def world_from_cam(self, bed_shift_m: np.ndarray) -> np.ndarray:
        """(4, 4) OpenCV camera -> world, m (bed_shift_m: (3,) shift, bed = world + it)."""
        shift = -np.asarray(bed_shift_m, float) if self.frame == "bed" else np.zeros(3)
        eye = np.asarray(self.eye_mm, float) / 1000.0 + shift
        target = np.asarray(self.target_mm, float) / 1000.0 + shift
        return look_at(eye, target, np.asarray(self.up, float))


DEFAULT_POSES: tuple[LookAt, ...] = (
    LookAt(eye_mm=(750.0, 0.0, 800.0), target_mm=(0.0, 0.0, 60.0)),
    LookAt(eye_mm=(-750.0, 0.0, 800.0), target_mm=(0.0, 0.0, 60.0)),
)
"""One unit each side of the couch (patient left, patient right), 1.0 m from the torso's
center line at 45 deg elevation, looking down at chest and abdomen; together they see the
anterior surface and both flanks down to the couch."""


class KinectConfig(Frozen):
    """The Kinect v2 pair; scenario table [kinect]."""

    noise: bool = True
    """Apply the device's imperfections (those in `effects`); false gives the ideal sensor."""
    effects: tuple[Effect, ...] = ALL_EFFECTS
    """Imperfections applied when noise is on (each switchable): axial, lateral, flying_pixels,
    invalid, interference, multipath, quantize, color (see twin.sensors.tof_noise)."""
    rate_hz: Annotated[float, Field(gt=0.0, le=30.0)] = 30.0
    """Frame rate of each unit, Hz (Kinect v2: 30 Hz)."""
    offset_ms: tuple[Annotated[float, Field(ge=0.0, le=1000.0)], ...] = (0.0, 12.0)
    """Start time of each unit's frame clock, ms, one per pose (the units are not triggered together)."""
    jitter_ms: Annotated[float, Field(ge=0.0, le=10.0)] = 0.5
    """RMS jitter of each frame's timestamp around its clock, ms (clipped to a quarter period)."""
    poses: Annotated[tuple[LookAt, ...], Field(min_length=1, max_length=4)] = DEFAULT_POSES
    """One pose per unit."""
    plate_center_mm: Vec3 = (0.0, 0.0, 120.0)
    """Calibration capture: center of the checkerboard plate, bed frame, mm (a plate held over the
    empty couch at the height of the torso's flanks)."""
    plate_yaw_deg: Annotated[float, Field(ge=-180.0, le=180.0)] = 0.0
    """Calibration plate: rotation about the vertical; 0 puts its long side along the couch."""
    plate_tilt_deg: Annotated[float, Field(ge=-60.0, le=60.0)] = 0.0
    """Calibration plate: tilt about its long side, deg (0: horizontal, face up)."""
    plate_square_mm: Annotated[float, Field(ge=10.0, le=100.0)] = 40.0
    """Calibration plate: side of one checker square, mm."""
    plate_inner_corners: tuple[Annotated[int, Field(ge=3, le=20)], Annotated[int, Field(ge=3, le=20)]] = (9, 6)
    """Calibration plate: inner corners (columns, rows); one odd and one even count of squares
    makes the pattern's orientation unambiguous."""

    @model_validator(mode="after")
    def _one_offset_per_pose(self) -> KinectConfig:
        if len(self.offset_ms) != len(self.poses):
            raise ValueError(f"offset_ms has {len(self.offset_ms)} values but there are {len(self.poses)} poses; "
                             "give one offset per camera")
        if len(set(self.effects)) != len(self.effects):
            raise ValueError("effects lists an imperfection twice")
        cols, rows = self.plate_inner_corners
        if (cols + 1) % 2 == (rows + 1) % 2:
            raise ValueError(f"plate_inner_corners = {list(self.plate_inner_corners)}: the squares per side "
                             "must be one odd and one even (else the plate looks the same turned by 180 deg)")
        return self

    @property
    def tof(self) -> ToFNoiseConfig:
        """The imperfections in force (all off without noise)."""
        return ToFNoiseConfig(**{name: self.noise and name in self.effects for name in ALL_EFFECTS})


# --- intrinsics and poses ----------------------------------------------------------------------


KINECT_V2 = Intrinsics(width_px=512, height_px=424, fx_px=365.5, fy_px=365.5, cx_px=254.9, cy_px=205.4)
"""Depth camera of a real Kinect v2 unit (factory intrinsics as read by libfreenect2, rounded)."""

CV_FROM_GL = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenGL camera axes (x right, y up, looking down -z) in the OpenCV camera frame."""


# --- timing ------------------------------------------------------------------------------------


def frame_times(cfg: KinectConfig, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """(C, T) float64 timestamps, s, of each unit's frames within [0, duration_s].

    Unit c's frame k is at offset_c + k / rate + j, j ~ N(0, jitter) clipped to a quarter
    period (frames never swap), then clipped to [0, duration_s]. T is the same for all
    units (the frames whose clock time fits for every unit). jitter_ms = 0 gives exactly
    regular timestamps and draws nothing from rng.
    """
    period = 1.0 / cfg.rate_hz
    offsets = np.asarray(cfg.offset_ms, float) / 1000.0
    n = int(np.floor((duration_s - offsets.max()) / period + 1e-9)) + 1 if duration_s >= offsets.max() else 0
    k = np.arange(n)
    times = offsets[:, None] + k[None, :] / cfg.rate_hz
    if cfg.jitter_ms > 0 and n:
        jitter = rng.normal(0.0, cfg.jitter_ms / 1000.0, times.shape)
        times = times + np.clip(jitter, -period / 4, period / 4)
    return np.clip(times, 0.0, duration_s)


def schedule(times: Sequence[np.ndarray]) -> list[tuple[float, int, int]]:
    """All sensors' samples in time order: (t_s, sensor, index) for times[sensor][index].

    The phantom's time only moves forward, so a run renders its sensors in this order.
    Ties keep the sensor order.
    """
    events = [(float(t), s, i) for s, ts in enumerate(times) for i, t in enumerate(np.ravel(ts))]
    events.sort(key=lambda e: (e[0], e[1], e[2]))
    return events


# --- observations ------------------------------------------------------------------------------

LABEL_NONE, LABEL_SKIN, LABEL_BED, LABEL_PLATE = 0, 1, 2, 3
LABEL_MARKER0 = 10
"""Labels of what a pixel sees; marker k is LABEL_MARKER0 + k."""

ALBEDO_RGB = {LABEL_NONE: (18, 18, 22), LABEL_SKIN: (224, 172, 150), LABEL_BED: (40, 62, 112),
              LABEL_PLATE: (250, 238, 190), LABEL_MARKER0: (232, 232, 232)}
"""Color-image albedo per label, 8-bit RGB: skin, a dark-blue couch, light-gray marker spheres
(NDI passive markers), the plate's light squares printed cream (its black squares come from
its texture). Chosen so that chromaticity thresholds separate them at any shading, as the
paper segments its clouds: markers are the only achromatic bright surface."""

SHADING_AMBIENT = 0.35
"""Share of the color image's light that does not depend on the incidence angle (room light)."""

PLATE_SUPERSAMPLE = 4
"""Frames showing the plate box-filter 4 x 4 sub-pixel samples of its texture (a camera pixel
integrates light; point-sampled, the checker corners are found with a bias that costs the
calibration accuracy: experiments/results/notes/sensors_and_recording.md)."""


@dataclass(frozen=True)
class KinectFrame:
    """One frame of one unit as the device gives it: what a pipeline may read. Clean from
    `render`, device-like after `corrupt`."""

    t_s: float
    """Timestamp, s: the state was rendered at this time."""
    camera: int
    """Index of the unit in the rig."""
    depth_m: np.ndarray
    """(H, W) float32 metric z-depth, 0 where invalid."""
    color: np.ndarray
    """(H, W, 3) uint8 RGB, registered to the depth image."""
    corrupted: bool = False
    """True once `corrupt` has applied the device's imperfections."""


@dataclass(frozen=True)
class KinectTruth:
    """Exact ground truth of one frame, from the model: the corruption's input and the tests'
    reference, never a pipeline's."""

    t_s: float
    """Timestamp, s: that of its frame."""
    camera: int
    """Index of the unit in the rig: that of its frame."""
    label: np.ndarray
    """(H, W) uint8: what each pixel's center ray hits (LABEL_*), LABEL_NONE where nothing."""
    cos_incidence: np.ndarray
    """(H, W) float32: cosine between the ray and the surface normal (clean depth), 0 where nothing."""


class TexturedSurface(Protocol):
    """A static textured mesh in world coordinates (the calibration plate)."""

    vertices_m: np.ndarray  # (V, 3) world, m
    faces: np.ndarray       # (F, 3) int
    uv: np.ndarray          # (V, 2) texture coordinates in [0, 1], v up
    texture: np.ndarray     # (h, w, 3) uint8


def incidence(depth_m: np.ndarray, intrinsics: Intrinsics, rays: np.ndarray) -> np.ndarray:
    """(H, W) float32 cosine of the incidence angle (ray vs surface normal) of a clean depth image,
    0 where depth is 0 (see twin.sensors.tof_noise.normals_from_gradients)."""
    cos = np.zeros(depth_m.shape, np.float32)
    rows, cols = valid_box(depth_m)
    z = depth_m[rows, cols]
    if z.size == 0:
        return cos
    # n' = (fx z_u, fy z_v, z + x_n fx z_u + y_n fy z_v) (sign aside); cos = z / (|n'| |r|), at most 1
    cos[rows, cols] = tof_kernels.incidence(np.ascontiguousarray(z, np.float32), np.ascontiguousarray(rays[rows, cols]),
                                            np.float32(intrinsics.fx_px), np.float32(intrinsics.fy_px))
    return cos


# --- the renderer ------------------------------------------------------------------------------


def _icosphere() -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    return np.asarray(sphere.vertices, np.float32), np.asarray(sphere.faces, np.int32)


def _read_framebuffer(renderer, znear_m: np.float32, zfar_m: np.float32, scene, flags):
    """Replaces pyrender's read-back of its offscreen framebuffer (pyrender.Renderer `renderer`):
    the label channel (segmentation pass) or RGB, and linear z-depth float32 (0: nothing)."""
    import pyrender
    from OpenGL import GL

    w, h = renderer._main_fb_dims
    GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, renderer._main_fb_ms)   # single-sampled: readable
    seg = bool(flags & pyrender.RenderFlags.SEG)
    # RGBA is the framebuffer's own layout: llvmpipe copies it (0.1 ms) where GL_RED or GL_RGB
    # go through a conversion (0.4 ms)
    rgba = np.frombuffer(GL.glReadPixels(0, 0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE), np.uint8).reshape(h, w, 4)
    buf = np.frombuffer(GL.glReadPixels(0, 0, w, h, GL.GL_DEPTH_COMPONENT, GL.GL_FLOAT), np.float32).reshape(h, w)
    color = np.ascontiguousarray(rgba[::-1, :, 0] if seg else rgba[::-1, :, :3])
    return color, tof_kernels.linear_depth(buf, znear_m, zfar_m)


class _Renderer:
    """One pyrender scene and offscreen renderer, tuned for exact depth at pixel centers.

    Two changes to pyrender's offscreen path, local to this renderer's GL context: its
    multisampled framebuffer is re-allocated with one sample (depth is then the depth at
    the pixel center in every pass, and the pass is about twice as fast on the CPU), and
    the read-back takes the framebuffer's RGBA bytes and linearizes depth in one compiled
    pass (tof_kernels.linear_depth). Dynamic meshes get their vertex buffer rewritten in place. Both rely on
    pyrender internals (pyrender-maintained 1.0); tests/test_kinect.py checks the depth of
    a plane against its analytic depth, which any change there would break.
    """

    def __init__(self, intrinsics: Intrinsics, znear_m: float = 0.1, zfar_m: float = 10.0):
        import pyrender

        self._pr = pyrender
        self.intrinsics = intrinsics
        self.znear_m, self.zfar_m = znear_m, zfar_m
        self.scene = pyrender.Scene(bg_color=(0.0, 0.0, 0.0, 0.0), ambient_light=(1.0, 1.0, 1.0))
        # pyrender's window coordinates put pixel i's center at i + 0.5: shift the principal point.
        camera = pyrender.IntrinsicsCamera(intrinsics.fx_px, intrinsics.fy_px, intrinsics.cx_px + 0.5,
                                           intrinsics.cy_px + 0.5, znear=znear_m, zfar=zfar_m)
        self.camera_node = self.scene.add(camera, pose=np.eye(4))
        self.renderer = pyrender.OffscreenRenderer(intrinsics.width_px, intrinsics.height_px)
        self._finalizer = weakref.finalize(self, _Renderer._release, self.renderer)
        self.renderer._renderer._read_main_framebuffer = functools.partial(
            _read_framebuffer, self.renderer._renderer, np.float32(znear_m), np.float32(zfar_m))
        self._single_sample_framebuffer()
        self.seg_map: dict = {}
        self._seg_programs: dict | None = None
        """Each primitive's segmentation program and uniform locations (`_seg_pass`); None before the first pass."""

    def add(self, vertices_m: np.ndarray, faces: np.ndarray, label: int, rgb: tuple[int, int, int],
            uv: np.ndarray | None = None, texture: np.ndarray | None = None, pose: np.ndarray | None = None):
        pr = self._pr
        if texture is not None:
            tex = pr.Texture(source=texture, source_channels="RGB",
                             sampler=pr.Sampler(magFilter=9729, minFilter=9987))  # LINEAR, LINEAR_MIPMAP_LINEAR
            material = pr.MetallicRoughnessMaterial(baseColorFactor=(1.0, 1.0, 1.0, 1.0), baseColorTexture=tex)
        else:
            material = pr.MetallicRoughnessMaterial(baseColorFactor=(*(np.asarray(rgb) / 255.0), 1.0))
        primitive = pr.Primitive(positions=np.asarray(vertices_m, np.float32), indices=np.asarray(faces, np.uint32),
                                 texcoord_0=None if uv is None else np.asarray(uv, np.float32), material=material)
        node = self.scene.add(pr.Mesh(primitives=[primitive]), pose=np.eye(4) if pose is None else pose)
        self.seg_map[node] = (label, 0, 0)
        return node

    def remove(self, node) -> None:
        self.scene.remove_node(node)
        self.seg_map.pop(node, None)
        if self._seg_programs is not None:
            for primitive in node.mesh.primitives:
                self._seg_programs.pop(primitive, None)

    def update_vertices(self, node, vertices_m: np.ndarray) -> None:
        """Rewrite a positions-only mesh's vertex buffer in place (no new GL objects)."""
        primitive = node.mesh.primitives[0]
        data = np.ascontiguousarray(vertices_m, dtype=np.float32)
        if primitive._vaid is None:  # not uploaded yet: pyrender uploads positions on first render
            primitive.positions = data
            return
        from OpenGL import GL

        platform = self.renderer._platform
        platform.make_current()
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, primitive._buffers[0])  # positions only: the buffer is the positions
        GL.glBufferSubData(GL.GL_ARRAY_BUFFER, 0, data.nbytes, data)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, 0)
        platform.make_uncurrent()

    def _single_sample_framebuffer(self) -> None:
        """Create pyrender's offscreen framebuffers now and give the multisampled one one sample."""
        from OpenGL import GL

        r = self.renderer._renderer
        platform = self.renderer._platform
        platform.make_current()
        r._configure_main_framebuffer()
        w, h = r._main_fb_dims
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, r._main_cb_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, 0, GL.GL_RGBA, w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, r._main_db_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, 0, GL.GL_DEPTH_COMPONENT24, w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, 0)
        platform.make_uncurrent()

    def render(self, world_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact z-depth (H, W) float32 and label (H, W) uint8: one flat segmentation pass
        (pyrender's the first time, which uploads the scene and compiles the program; `_seg_pass` after)."""
        self.scene.set_pose(self.camera_node, world_from_cam @ CV_FROM_GL)
        if self._seg_programs is None:
            label, depth = self.renderer.render(self.scene, flags=self._pr.RenderFlags.SEG, seg_node_map=self.seg_map)
            self._seg_programs = {}
        else:
            label, depth = self._seg_pass()
        return depth, label

    def _seg_pass(self) -> tuple[np.ndarray, np.ndarray]:
        """pyrender's segmentation pass (pyrender.Renderer._forward_pass with RenderFlags.SEG and
        OffscreenRenderer.render around it) without its per-pass Python work: each primitive's
        program and uniform locations are looked up once, and the GL state that pass sets for every
        primitive (the same for all in a SEG pass) is set once. The same GL calls draw with the same
        values in the same order, so the images are the same bit for bit (tests/test_kinect.py);
        7.26 -> 6.44 CPU-ms a pass of the default scene, interleaved with pyrender's in one process
        (experiments/results/notes/run_speed.md)."""
        from OpenGL import GL

        r, scene = self.renderer._renderer, self.scene
        flags = self._pr.RenderFlags.SEG | self._pr.RenderFlags.OFFSCREEN
        self.renderer._platform.make_current()
        r._update_context(scene, flags)  # uploads meshes added since (marker spheres)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, r._main_fb_ms)
        GL.glViewport(0, 0, r.viewport_width, r.viewport_height)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDepthRange(0.0, 1.0)
        GL.glClearColor(0.0, 0.0, 0.0, 1.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)
        GL.glDisable(GL.GL_MULTISAMPLE)
        GL.glEnable(GL.GL_CULL_FACE)
        GL.glEnable(GL.GL_BLEND)
        GL.glCullFace(GL.GL_BACK)
        GL.glBlendFunc(GL.GL_ONE, GL.GL_ZERO)
        GL.glPolygonMode(GL.GL_FRONT_AND_BACK, GL.GL_FILL)
        GL.glDisable(GL.GL_PROGRAM_POINT_SIZE)
        view, projection = r._get_camera_matrices(scene)
        view, projection = (np.ascontiguousarray(m.T, np.float32) for m in (view, projection))  # GL's column order
        for node in r._sorted_mesh_nodes(scene):
            if not node.mesh.is_visible or node not in self.seg_map:
                continue
            color = (np.asarray(self.seg_map[node]) / 255.0).astype(np.float32)
            model = np.ascontiguousarray(scene.get_pose(node).T, np.float32)
            for primitive in node.mesh.primitives:
                program, at_view, at_projection, at_model, at_color = self._seg_program(primitive, flags)
                GL.glUseProgram(program)
                GL.glUniformMatrix4fv(at_view, 1, GL.GL_FALSE, view)
                GL.glUniformMatrix4fv(at_projection, 1, GL.GL_FALSE, projection)
                GL.glUniform3fv(at_color, 1, color)
                GL.glUniformMatrix4fv(at_model, 1, GL.GL_FALSE, model)
                GL.glBindVertexArray(primitive._vaid)
                GL.glDrawElementsInstanced(primitive.mode, primitive.indices.size, GL.GL_UNSIGNED_INT, None,
                                           1 if primitive.poses is None else len(primitive.poses))
                GL.glBindVertexArray(0)
        GL.glUseProgram(0)
        GL.glFlush()
        return r._read_main_framebuffer(scene, flags)

    def _seg_program(self, primitive, flags) -> tuple[int, int, int, int, int]:
        """The segmentation program pyrender draws `primitive` with and its uniforms' locations."""
        if primitive not in self._seg_programs:
            from OpenGL import GL
            from pyrender.constants import ProgramFlags

            program = self.renderer._renderer._get_primitive_program(primitive, flags, ProgramFlags.USE_MATERIAL)
            pid = program._program_id
            self._seg_programs[primitive] = (pid, *(GL.glGetUniformLocation(pid, n) for n in ("V", "P", "M", "color")))
        return self._seg_programs[primitive]

    def render_flat_color(self, world_from_cam: np.ndarray, supersample: int = 1) -> np.ndarray:
        """Unlit albedo/texture color (H, W, 3) uint8 (for textured surfaces), the mean of
        supersample x supersample passes shifted by sub-pixel offsets: a box filter over each
        pixel, as a camera pixel integrates light."""
        self.scene.set_pose(self.camera_node, world_from_cam @ CV_FROM_GL)
        camera = self.camera_node.camera
        cx, cy = camera.cx, camera.cy
        total = np.zeros((self.intrinsics.height_px, self.intrinsics.width_px, 3), np.float32)
        try:
            for i in range(supersample):
                for j in range(supersample):
                    camera.cx = cx + (i + 0.5) / supersample - 0.5
                    camera.cy = cy + (j + 0.5) / supersample - 0.5
                    color, _ = self.renderer.render(self.scene, flags=self._pr.RenderFlags.FLAT)
                    total += color
        finally:
            camera.cx, camera.cy = cx, cy
        return np.rint(total / supersample ** 2).astype(np.uint8)

    def close(self) -> None:
        """Free this renderer's GL objects and context (also done when it is garbage-collected
        or at exit)."""
        self._finalizer()
        self.renderer = None

    @staticmethod
    def _release(renderer) -> None:
        """With EGL the display is left initialized: pyrender's own delete() calls eglTerminate,
        which would kill every other renderer's context on the same device (other rigs)."""
        platform = renderer._platform
        if type(platform).__name__ != "EGLPlatform":
            renderer.delete()
            return
        from OpenGL import EGL

        platform.make_current()
        renderer._renderer.delete()
        EGL.eglMakeCurrent(platform._egl_display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        EGL.eglDestroyContext(platform._egl_display, platform._egl_context)
        platform._egl_context = None
        platform._egl_display = None   # so that pyrender's __del__ hooks do not eglTerminate it


_ALBEDO_LUT_U8 = np.array([ALBEDO_RGB[min(k, LABEL_MARKER0)] if k >= LABEL_MARKER0 or k in ALBEDO_RGB
                           else ALBEDO_RGB[LABEL_NONE] for k in range(256)], np.uint8).reshape(256, 1, 3)
"""Color albedo by label value, for cv2.LUT."""


def shade(label: np.ndarray, cos_incidence: np.ndarray, albedo_rgb: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) uint8 color: albedo x (ambient + (1 - ambient) cos); the background is unshaded.

    albedo_rgb: (H, W, 3) per-pixel albedo (a textured pass), else the label's ALBEDO_RGB.
    The light is quantized to 1/255 (OpenCV lookup and saturating multiply).
    """
    import cv2

    if albedo_rgb is None:  # compiled: one pass (the OpenCV calls below took ~1 ms a frame)
        return tof_kernels.shade(np.ascontiguousarray(label), np.ascontiguousarray(cos_incidence, np.float32),
                                 _ALBEDO_LUT_U8.reshape(256, 3), np.float32(255 * SHADING_AMBIENT),
                                 np.float32(255 * (1.0 - SHADING_AMBIENT)))
    albedo = np.array(albedo_rgb, dtype=np.uint8, order="C")
    albedo[label == 0] = ALBEDO_RGB[LABEL_NONE]
    light = np.float32(255 * SHADING_AMBIENT) + np.float32(255 * (1.0 - SHADING_AMBIENT)) * cos_incidence
    light = light.astype(np.uint8)
    light[label == 0] = 255
    return cv2.multiply(albedo, cv2.cvtColor(light, cv2.COLOR_GRAY2RGB), scale=1.0 / 255.0)


class KinectRig:
    """The Kinect units of one scene: true poses, one shared renderer, clean render and corruption.

    skin_faces: the skin's fixed topology; bed: the couch (world) or None; bed_shift_m:
    (3,) shift of the bed frame (poses given in the bed frame are resolved with it).
    """

    def __init__(self, cfg: KinectConfig, *, skin_faces: np.ndarray, bed: Mesh | None = None,
                 bed_shift_m: np.ndarray | None = None, intrinsics: Intrinsics = KINECT_V2):
        self.cfg = cfg
        self.intrinsics = intrinsics
        self.bed_shift_m = np.zeros(3) if bed_shift_m is None else np.asarray(bed_shift_m, float)
        self.world_from_cam = np.stack([pose.world_from_cam(self.bed_shift_m) for pose in cfg.poses])
        """(C, 4, 4) true camera poses (ground truth; pipelines use the calibrated estimate)."""
        self.rays = intrinsics.rays()
        self._gl = _Renderer(intrinsics)
        self._skin_faces = np.asarray(skin_faces, np.int32)
        self._skin_node = None
        self._bed_node = None if bed is None else self._gl.add(bed.vertices_m, bed.faces, LABEL_BED,
                                                               ALBEDO_RGB[LABEL_BED])
        self._unit_sphere = _icosphere()
        self._marker_nodes: list = []
        self._plate_node = None
        self._plate: TexturedSurface | None = None
        self._last_clean: dict[int, KinectFrame] = {}

    @classmethod
    def from_phantom(cls, cfg: KinectConfig, phantom) -> KinectRig:
        """The rig around a twin.phantom.Phantom; raises ScenarioError if a unit sees no skin."""
        from twin.phantom.state import Mesh

        skin = phantom.anatomy.organs["skin"]
        rig = cls(cfg, skin_faces=skin.faces, bed=phantom.bed(), bed_shift_m=phantom.bed_shift_m)
        try:
            rig.check_view(Mesh(skin.vertices_m - phantom.bed_shift_m, skin.faces))
        except ScenarioError:
            rig.close()
            raise
        return rig

    @property
    def n_cameras(self) -> int:
        return len(self.world_from_cam)

    def __enter__(self) -> KinectRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Free the GL context (the rig cannot render afterwards)."""
        self._gl.close()

    def visible_skin_fraction(self, skin: Mesh, camera: int) -> float:
        """Fraction of skin vertices in the unit's field of view, in range and facing it (no occlusion test)."""
        import trimesh

        normals = trimesh.Trimesh(skin.vertices_m, skin.faces, process=False).vertex_normals
        cam_from_world = np.linalg.inv(self.world_from_cam[camera])
        p = transform_points(cam_from_world, skin.vertices_m)
        rotation = np.eye(4)
        rotation[:3, :3] = cam_from_world[:3, :3]
        n = transform_points(rotation, np.asarray(normals, float))
        lo, hi = tof_noise.RANGE_M
        z = p[:, 2]
        u, v = self.intrinsics.project(np.stack([p[:, 0], p[:, 1], np.where(z > 1e-6, z, 1.0)], axis=1)).T
        seen = ((z >= lo) & (z <= hi) & (u >= 0) & (u <= self.intrinsics.width_px - 1)
                & (v >= 0) & (v <= self.intrinsics.height_px - 1) & (np.einsum("ij,ij->i", n, p) < 0))
        return float(seen.mean())

    def check_view(self, skin: Mesh) -> None:
        """Raise ScenarioError (one line) for a unit that sees none of the skin."""
        for c in range(self.n_cameras):
            if self.visible_skin_fraction(skin, c) == 0.0:
                pose = self.cfg.poses[c]
                raise ScenarioError(
                    f"kinect.poses[{c}] (eye_mm = {list(pose.eye_mm)}, target_mm = {list(pose.target_mm)}, "
                    f"frame = {pose.frame}) sees no skin: no skin point faces it within its "
                    f"{self.intrinsics.fov_x_deg:.0f} x {self.intrinsics.fov_y_deg:.0f} deg field of view at "
                    f"{tof_noise.RANGE_M[0]}-{tof_noise.RANGE_M[1]} m")

    # -- scene updates

    def _set_skin(self, vertices_m: np.ndarray | None) -> None:
        if vertices_m is None:
            if self._skin_node is not None:
                self._skin_node.mesh.is_visible = False
            return
        if self._skin_node is None:
            self._skin_node = self._gl.add(vertices_m, self._skin_faces, LABEL_SKIN, ALBEDO_RGB[LABEL_SKIN])
        else:
            self._gl.update_vertices(self._skin_node, vertices_m)
        self._skin_node.mesh.is_visible = True

    def _set_markers(self, centers_m: np.ndarray, radius_m: float) -> None:
        centers_m = np.asarray(centers_m, float).reshape(-1, 3)
        if len(centers_m) > 256 - LABEL_MARKER0:
            raise ValueError(f"at most {256 - LABEL_MARKER0} marker spheres, got {len(centers_m)}")
        vertices, faces = self._unit_sphere
        while len(self._marker_nodes) < len(centers_m):
            k = len(self._marker_nodes)
            self._marker_nodes.append(self._gl.add(vertices, faces, LABEL_MARKER0 + k, ALBEDO_RGB[LABEL_MARKER0]))
        for k, node in enumerate(self._marker_nodes):
            show = k < len(centers_m) and radius_m > 0
            node.mesh.is_visible = show
            if show:
                pose = np.diag([radius_m, radius_m, radius_m, 1.0])
                pose[:3, 3] = centers_m[k]
                self._gl.scene.set_pose(node, pose)

    def _set_plate(self, plate: TexturedSurface | None) -> None:
        if self._plate_node is not None and plate is not self._plate:
            self._gl.remove(self._plate_node)
            self._plate_node, self._plate = None, None
        if plate is not None and self._plate_node is None:
            self._plate_node = self._gl.add(plate.vertices_m, plate.faces, LABEL_PLATE, ALBEDO_RGB[LABEL_PLATE],
                                            uv=plate.uv, texture=plate.texture)
            self._plate = plate

    # -- rendering

    def render(self, state: PhantomState, camera: int) -> tuple[KinectFrame, KinectTruth]:
        """Clean frame of unit `camera` at state.t_s and its truth: skin, couch and the state's marker spheres."""
        return self.render_scene(camera, t_s=state.t_s, skin_vertices_m=state.skin.vertices_m,
                                 marker_centers_m=state.marker_centers_m, marker_radius_m=state.marker_radius_m)

    def render_scene(self, camera: int, *, t_s: float, skin_vertices_m: np.ndarray | None = None,
                     marker_centers_m: np.ndarray | None = None, marker_radius_m: float = 0.0,
                     plate: TexturedSurface | None = None) -> tuple[KinectFrame, KinectTruth]:
        """Clean frame of any scene and its truth: the couch, optionally the skin, marker spheres
        (world, m) and a plate.

        With a plate the color image's albedo comes from a textured pass (the checkerboard).
        """
        if not 0 <= camera < self.n_cameras:
            raise IndexError(f"camera {camera} not in the rig ({self.n_cameras} units)")
        self._set_skin(skin_vertices_m)
        self._set_markers(np.zeros((0, 3)) if marker_centers_m is None else marker_centers_m, marker_radius_m)
        self._set_plate(plate)
        world_from_cam = self.world_from_cam[camera]
        depth, label = self._gl.render(world_from_cam)
        cos = incidence(depth, self.intrinsics, self.rays)
        albedo = self._gl.render_flat_color(world_from_cam, PLATE_SUPERSAMPLE) if plate is not None else None
        frame = KinectFrame(t_s=float(t_s), camera=camera, depth_m=depth, color=shade(label, cos, albedo))
        self._last_clean[camera] = frame
        return frame, KinectTruth(t_s=float(t_s), camera=camera, label=label, cos_incidence=cos)

    def corrupt(self, frame: KinectFrame, truth: KinectTruth, rng: np.random.Generator,
                others: Sequence[KinectFrame] | None = None) -> KinectFrame:
        """The device's view of a clean frame (imperfections per cfg.tof), with an explicit Generator.

        truth: the frame's own (from the same `render`): the corruption's input (what each
        pixel sees for its infrared reflectance and multipath, the incidence angle for the
        axial noise); nothing of it reaches the returned frame but through the noise.

        others: clean frames of the other units lighting the scene (interference); by default
        the latest clean frame rendered for each other unit of this rig. With `others` given,
        corrupt only reads immutable rig data and may run on a worker thread while the main
        thread renders the next frame (GL stays on the thread that created the rig); give
        each unit its own Generator and the result does not depend on the threading.
        """
        if frame.corrupted:
            raise ValueError("frame is already corrupted; corrupt the clean frame")
        if truth.camera != frame.camera or truth.t_s != frame.t_s:
            raise ValueError(f"truth of unit {truth.camera} at t = {truth.t_s} s given for the frame of unit "
                             f"{frame.camera} at t = {frame.t_s} s; pass the truth that render returned with it")
        cfg = self.cfg.tof
        if others is None:
            others = self.interferers(frame.camera)
        illuminators = [Illuminator(self.world_from_cam[f.camera], f.depth_m) for f in others
                        if f.camera != frame.camera]
        depth, resampling = tof_noise.corrupt_depth(
            frame.depth_m, truth.cos_incidence, truth.label, rng, cfg, rays=self.rays, K=self.intrinsics.K,
            world_from_cam=self.world_from_cam[frame.camera], others=illuminators)
        color = frame.color if resampling is None else resampling.apply(frame.color)  # registered through depth
        color = tof_noise.corrupt_color(color, rng, cfg, box=valid_box(frame.depth_m))
        return replace(frame, depth_m=depth, color=color, corrupted=True)

    def interferers(self, camera: int) -> list[KinectFrame]:
        """The latest clean frame rendered for each other unit of this rig (corrupt's default `others`)."""
        return [f for c, f in self._last_clean.items() if c != camera]

    def capture(self, state: PhantomState, camera: int, rng: np.random.Generator) -> KinectFrame:
        """render + corrupt (corrupt only with cfg.noise): the frame a run records (observation only)."""
        frame, truth = self.render(state, camera)
        return self.corrupt(frame, truth, rng) if self.cfg.noise else frame


class KinectLog:
    """The obs/kinect.npz arrays, filled frame by frame and readable at any point.

    times: (C, T) the units' frame timestamps (frame_times); world_from_cam_est: (C, 4, 4)
    the calibrated poses (NaN for a unit whose calibration failed). Frames not yet taken
    read as depth 0 and t_s NaN. Memory: C x T x 424 x 512 x 7 bytes (depth and color, 91 MB
    per second of a 30 Hz pair), allocated as frames arrive; with `store` (a
    twin.store.ChunkedWriter) the frames go there instead, each unit's in its frame order,
    and memory holds one chunk per unit.
    """

    def __init__(self, rig: KinectRig, times: np.ndarray, world_from_cam_est: np.ndarray, store=None):
        self._rig = rig
        self._times = np.asarray(times, float)
        self._est = np.asarray(world_from_cam_est, float)
        self._frames: dict[tuple[int, int], np.ndarray] = {}
        self._store = store
        self._taken = np.zeros(self._times.shape[0], int)
        if store is not None:
            c, hw = self._times.shape[0], (rig.intrinsics.height_px, rig.intrinsics.width_px)
            self._series = {"t_s": store.series("t_s", (), np.float64, lead_shape=(c,)),
                            "depth_m": store.series("depth_m", hw, np.float32, lead_shape=(c,), fill=0.0),
                            "color": store.series("color", (*hw, 3), np.uint8, lead_shape=(c,), fill=0)}
            for name, value in self._static().items():
                store.put(name, value)

    def __len__(self) -> int:
        return int(self._taken.sum())

    def _static(self) -> dict[str, np.ndarray]:
        return {"K": self._rig.intrinsics.K, "world_from_cam_true": self._rig.world_from_cam.copy(),
                "world_from_cam_est": self._est.copy()}

    def append(self, camera: int, index: int, frame: KinectFrame) -> None:
        """Record unit `camera`'s frame number `index` (its column in times)."""
        if abs(frame.t_s - self._times[camera, index]) > 1e-9:
            raise ValueError(f"frame at t = {frame.t_s} s is not unit {camera}'s frame {index} "
                             f"(t = {self._times[camera, index]} s)")
        if self._store is not None:
            if index != self._taken[camera]:
                raise ValueError(f"unit {camera}'s frame {index} out of order (a store is written in frame "
                                 f"order; {self._taken[camera]} taken)")
            for name, value in (("t_s", self._times[camera, index]), ("depth_m", frame.depth_m),
                                ("color", frame.color)):
                self._series[name].append(value, (camera,))
        else:
            self._frames[(camera, index)] = (frame.depth_m, frame.color)
        self._taken[camera] += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """t_s (C, T) s, depth_m (C, T, H, W) float32 m (0 invalid), color (C, T, H, W, 3) uint8
        (registered to the depth), K (3, 3), world_from_cam_true (C, 4, 4), world_from_cam_est
        (C, 4, 4)."""
        c, t = self._times.shape
        if self._store is not None:
            from twin.store import open_store, read_all

            self._store.flush()
            stored = read_all(open_store(self._store.path))
            for name, fill in (("t_s", np.nan), ("depth_m", 0.0), ("color", 0)):
                v = stored[name]
                pad = np.full((c, t - v.shape[1], *v.shape[2:]), fill, v.dtype)
                stored[name] = np.concatenate([v, pad], axis=1)
            return stored
        intr = self._rig.intrinsics
        depth = np.zeros((c, t, intr.height_px, intr.width_px), np.float32)
        color = np.zeros((c, t, intr.height_px, intr.width_px, 3), np.uint8)
        t_s = np.full((c, t), np.nan)
        for (camera, index), (d, rgb) in self._frames.items():
            depth[camera, index] = d
            color[camera, index] = rgb
            t_s[camera, index] = self._times[camera, index]
        return {"t_s": t_s, "depth_m": depth, "color": color, **self._static()}
