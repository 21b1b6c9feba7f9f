"""Offscreen rendering of object models (colour, depth in mm, instance masks) over pyrender.

One ``Renderer`` owns one EGL context and a pyrender scene; meshes are uploaded once (cached
by key) and only their poses change between calls, so rendering many views or many
estimates costs no context or buffer set-up. OpenGL contexts are bound to a thread: use one
renderer per thread (``get_renderer`` keeps a cached one per thread and image size).

Frames: poses are BOP's model-to-camera ``x_cam = R @ x_model + t`` (mm) in the OpenCV camera
frame (x right, y down, z forward); the OpenGL flip is done here.
"""
from __future__ import annotations

import os
import threading
from dataclasses import dataclass

import numpy as np

from .mesh import Mesh

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
if not hasattr(np, "infty"):  # pyrender 0.1.45 still uses np.infty (removed in numpy 2)
    np.infty = np.inf  # type: ignore[attr-defined]

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])
# Depth precision of a 24-bit z-buffer is about z^2 / (znear * 2^24): 0.001 mm at 450 mm with
# znear = 10 mm. Nothing closer than znear is drawn.
ZNEAR_MM = 10.0
ZFAR_MM = 30000.0


@dataclass(frozen=True)
class RenderResult:
    """Output of ``Renderer.render``.

    color: (H, W, 3) uint8 or None; depth: (H, W) float32 z-depth in mm (0 = background) or None;
    masks: per object (H, W) bool silhouettes, each as if alone (unoccluded), or None;
    visib_label: (H, W) int16, index of the visible object per pixel, -1 for background, or None.
    """

    color: np.ndarray | None
    depth: np.ndarray | None
    masks: list | None
    visib_label: np.ndarray | None


class Renderer:
    """An offscreen renderer of fixed image size (width, height) in pixels."""

    def __init__(self, width: int, height: int, znear: float = ZNEAR_MM, zfar: float = ZFAR_MM,
                 msaa: bool = True, depth_bits: int = 24):
        """``msaa=False`` renders one sample per pixel, at the pixel centre (pyrender's default is
        4x multisampling, whose depth read-back is one sub-pixel sample, not the centre);
        ``depth_bits`` 16 / 24 / 32 sets the z-buffer precision. ``msaa=False, depth_bits=16``
        reproduces the BOP toolkit's vispy depth renderer (single-sample FBO, 16-bit depth)."""
        self.width = int(width)
        self.height = int(height)
        self.znear = float(znear)
        self.zfar = float(zfar)
        self._pyrender, self._renderer = _offscreen(self.width, self.height)
        _keep_egl_display(self._renderer)
        self._scene = self._pyrender.Scene(bg_color=np.zeros(4), ambient_light=np.full(3, 0.5))
        self._meshes: dict = {}
        self._cam_node = None
        self._light_node = None
        self._obj_nodes: list = []
        # what the scene's camera / light / object nodes were set up for (kept while unchanged between calls)
        self._cam_key = self._light_key = None
        self._obj_keys: list = []
        if not msaa or depth_bits != 24:
            self._set_framebuffer(msaa, depth_bits)

    def _set_framebuffer(self, msaa: bool, depth_bits: int) -> None:
        """Re-specify pyrender's offscreen render targets (samples, depth format) once."""
        from OpenGL import GL

        formats = {16: GL.GL_DEPTH_COMPONENT16, 24: GL.GL_DEPTH_COMPONENT24, 32: GL.GL_DEPTH_COMPONENT32}
        if depth_bits not in formats:
            raise ValueError(f"Renderer: depth_bits must be 16, 24 or 32, got {depth_bits}")
        self._setup([], np.eye(3), 0.0, 0.0, (0, 0, 0), None)
        self._renderer.render(self._scene, flags=self._pyrender.RenderFlags.DEPTH_ONLY)  # allocates the targets
        r = self._renderer._renderer  # pyrender.Renderer: renders into _main_fb_ms, blits to _main_fb
        self._renderer._platform.make_current()
        samples = 4 if msaa else 0
        w, h = r._main_fb_dims
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, r._main_cb_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, GL.GL_RGBA, w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, r._main_db_ms)
        GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, formats[depth_bits], w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, r._main_db)
        GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, formats[depth_bits], w, h)
        GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, 0)

    # ------------------------------------------------------------------ meshes
    def has_mesh(self, key) -> bool:
        return key in self._meshes

    def add_mesh(self, key, mesh: Mesh) -> None:
        """Upload ``mesh`` under ``key`` once; later calls with the same key are no-ops."""
        if key in self._meshes:
            return
        import trimesh

        pr = self._pyrender
        colors = mesh.vertex_colors
        if colors is None:
            colors = np.full((mesh.n_vertices, 3), 180, dtype=np.uint8)
        faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        if len(faces) == 0:
            raise ValueError(f"Renderer.add_mesh({key!r}): the mesh has no faces to render")
        tm = trimesh.Trimesh(vertices=np.asarray(mesh.vertices, dtype=np.float64), faces=faces, process=False)
        normals = np.asarray(mesh.normals if mesh.normals is not None else tm.vertex_normals, dtype=np.float32)
        # Per-vertex colours as the primitive's COLOR_0 (pyrender's from_trimesh drops them when a
        # material is given), linearised: pyrender multiplies them in linear light, then applies 1/2.2.
        rgba = np.ones((len(colors), 4), np.float32)
        rgba[:, :3] = (np.asarray(colors, np.float32) / 255.0) ** 2.2
        material = pr.MetallicRoughnessMaterial(metallicFactor=0.0, roughnessFactor=0.9, baseColorFactor=np.ones(4),
                                                alphaMode="OPAQUE")
        prim = pr.Primitive(positions=np.asarray(mesh.vertices, np.float32), normals=normals, color_0=rgba,
                            indices=faces.astype(np.int32), material=material, mode=pr.constants.GLTF.TRIANGLES)
        self._meshes[key] = pr.Mesh(primitives=[prim])

    # ------------------------------------------------------------------ rendering
    def _setup(self, objects, K, light_intensity, ambient, bg_color, light_dir_cam):
        """Point the scene at this call's camera, light and objects.

        The camera and light nodes are kept while their parameters are unchanged, and the object nodes
        while the same meshes are drawn (only their poses are set): rendering many poses of one object
        with one camera (render-and-compare) costs no scene rebuild. A node set to a pose draws exactly
        as a new node at that pose (pyrender reads the pose matrix as given either way).
        """
        pr = self._pyrender
        scene = self._scene
        objects = list(objects)
        keys = [key for key, _, _ in objects]
        for key in keys:
            if key not in self._meshes:
                raise KeyError(f"Renderer: no mesh added under key {key!r}; call add_mesh first")
        K = np.asarray(K, dtype=np.float64)
        cam_key = (K.tobytes(), self.znear, self.zfar)
        if cam_key != self._cam_key:
            cam = pr.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2], znear=self.znear,
                                      zfar=self.zfar)
            if self._cam_node is not None:
                scene.remove_node(self._cam_node)
            self._cam_node = scene.add(cam, pose=np.eye(4))
            self._cam_key = cam_key
        # Directional light in camera coordinates (default: from the camera, a headlight).
        d = np.asarray(light_dir_cam if light_dir_cam is not None else (0.0, 0.0, 1.0), dtype=np.float64)
        light_key = (float(light_intensity), d.tobytes())
        if light_key != self._light_key:
            if self._light_node is not None:
                scene.remove_node(self._light_node)
            self._light_node = scene.add(pr.DirectionalLight(color=np.ones(3), intensity=float(light_intensity)),
                                         pose=_light_pose(d))
            self._light_key = light_key
        scene.ambient_light = np.full(3, float(ambient))
        scene.bg_color = np.concatenate([np.asarray(bg_color, dtype=np.float64) / 255.0, [1.0]])
        poses = [_CV_TO_GL @ _pose_matrix(R, t) for _, R, t in objects]
        if keys == self._obj_keys:
            for node, pose in zip(self._obj_nodes, poses):
                scene.set_pose(node, pose)
            return
        for node in self._obj_nodes:
            scene.remove_node(node)
        self._obj_nodes = [scene.add(self._meshes[key], pose=pose) for key, pose in zip(keys, poses)]
        self._obj_keys = keys

    def render(
        self,
        objects: list,
        K: np.ndarray,
        *,
        color: bool = True,
        depth: bool = True,
        masks: bool = False,
        light_intensity: float = 3.0,
        ambient: float = 0.5,
        bg_color=(0, 0, 0),
        light_dir_cam=None,
    ) -> RenderResult:
        """Render ``objects`` = [(key, R (3,3), t (3,) mm), ...] with intrinsics ``K`` (3, 3).

        ``masks=True`` adds each object's unoccluded silhouette (one depth-only pass per
        object) and the visible-object label map.
        """
        pr = self._pyrender
        objects = list(objects)
        self._setup(objects, K, light_intensity, ambient, bg_color, light_dir_cam)
        col = dep = None
        if color:
            c, d = self._renderer.render(self._scene, flags=pr.RenderFlags.NONE)
            col = np.ascontiguousarray(c[:, :, :3])
            dep = np.ascontiguousarray(d, dtype=np.float32) if depth else None
        elif depth or masks:
            dep = np.ascontiguousarray(self._renderer.render(self._scene, flags=pr.RenderFlags.DEPTH_ONLY), dtype=np.float32)
        obj_masks = label = None
        if masks:
            obj_masks = []
            label = np.full((self.height, self.width), -1, dtype=np.int16)
            best = np.full((self.height, self.width), np.inf, dtype=np.float32)
            scene = self._scene
            for node in self._obj_nodes:
                scene.remove_node(node)
            for i, node in enumerate(self._obj_nodes):
                scene.add_node(node)
                d_i = np.asarray(self._renderer.render(scene, flags=pr.RenderFlags.DEPTH_ONLY), dtype=np.float32)
                scene.remove_node(node)
                m = d_i > 0
                obj_masks.append(m)
                closer = m & (d_i < best)
                best[closer] = d_i[closer]
                label[closer] = i
            for node in self._obj_nodes:
                scene.add_node(node)
            if dep is None:
                dep = np.where(np.isfinite(best), best, 0).astype(np.float32)
        if not depth:
            dep = None
        return RenderResult(col, dep, obj_masks, label)

    def render_depth(self, key, R: np.ndarray, t: np.ndarray, K: np.ndarray, *, znear: float | None = None,
                     zfar: float | None = None) -> np.ndarray:
        """(H, W) float32 z-depth in mm of one object alone (0 = background).

        ``znear`` / ``zfar`` (mm) replace the clipping planes for this call (planes tight around
        the object give a finer depth quantisation). Back faces are culled.
        """
        if znear is None and zfar is None:
            return self.render([(key, R, t)], K, color=False, depth=True).depth
        saved = self.znear, self.zfar
        try:
            self.znear = saved[0] if znear is None else float(znear)
            self.zfar = saved[1] if zfar is None else float(zfar)
            return self.render([(key, R, t)], K, color=False, depth=True).depth
        finally:
            self.znear, self.zfar = saved

    def is_alive(self) -> bool:
        """Whether this renderer can still render (not closed, its GL context current-able)."""
        if self._renderer is None:
            return False
        try:
            self._renderer._platform.make_current()
        except Exception:
            return False
        return True

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None


RENDER_FIX = ("headless rendering needs EGL (PYOPENGL_PLATFORM=egl EGL_PLATFORM=surfaceless, the EGL/Mesa "
              "libraries: `make sysdeps` as root) or OSMesa (PYOPENGL_PLATFORM=osmesa after `make setup OSMESA=1`); "
              "`bopbench doctor` checks it")


def _offscreen(width: int, height: int):
    """``(pyrender, OffscreenRenderer)``; a platform that cannot make a context is a BackendError saying
    which platform was asked for, what failed and how to mend it."""
    platform = os.environ.get("PYOPENGL_PLATFORM", "")
    try:
        import pyrender  # imported late: PYOPENGL_PLATFORM must be set first

        return pyrender, pyrender.OffscreenRenderer(width, height)
    except Exception as exc:  # ImportError (no libEGL/libOSMesa), ValueError (unknown platform), GL errors
        from .errors import BackendError

        raise BackendError(f"offscreen rendering failed with PYOPENGL_PLATFORM={platform!r}: "
                           f"{type(exc).__name__}: {exc}; {RENDER_FIX}") from exc


def _pose_matrix(R, t) -> np.ndarray:
    """(4, 4) float64 ``[R t; 0 1]`` of R (3, 3) and t (3,) mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def _light_pose(d_cam: np.ndarray) -> np.ndarray:
    """(4, 4) OpenGL pose of a directional light shining along ``d_cam`` (3,) (OpenCV camera frame)."""
    d = d_cam / np.linalg.norm(d_cam)
    z_gl = -(_CV_TO_GL[:3, :3] @ d)  # pyrender lights shine along their -z axis
    x_gl = np.cross([0.0, 1.0, 0.0], z_gl)
    if np.linalg.norm(x_gl) < 1e-6:
        x_gl = np.array([1.0, 0.0, 0.0])
    x_gl /= np.linalg.norm(x_gl)
    y_gl = np.cross(z_gl, x_gl)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x_gl, y_gl, z_gl], axis=1)
    return pose


def _keep_egl_display(offscreen) -> None:
    """Make closing (or garbage-collecting) this renderer destroy only its own EGL context.

    pyrender's EGL back-end calls ``eglTerminate`` on the display every renderer of the process
    shares, which kills all the other live renderers (their next call fails with
    EGL_BAD_DISPLAY). Leaving the display initialised costs nothing.
    """
    plat = getattr(offscreen, "_platform", None)
    if plat is None or not hasattr(plat, "_egl_display"):
        return  # not the EGL platform

    def delete_context():
        from OpenGL.EGL import eglDestroyContext

        if plat._egl_display is not None and plat._egl_context is not None:
            eglDestroyContext(plat._egl_display, plat._egl_context)
        plat._egl_context = None
        plat._egl_display = None

    plat.delete_context = delete_context


_local = threading.local()


def get_renderer(width: int, height: int, msaa: bool = True) -> Renderer:
    """A renderer of this size (and multisampling, see :class:`Renderer`) cached per thread (OpenGL contexts
    are thread-bound)."""
    cache = getattr(_local, "renderers", None)
    if cache is None:
        cache = _local.renderers = {}
    key = (int(width), int(height), bool(msaa))
    if key not in cache:
        cache[key] = Renderer(key[0], key[1], msaa=key[2])
    return cache[key]


def gl_driver() -> str:
    """The OpenGL implementation that renders here, ``"<GL_RENDERER> | <GL_VERSION>"`` (e.g.
    ``"llvmpipe (LLVM 15.0.6, 256 bits) | 4.5 (Core Profile) Mesa 22.3.6"``): rendered images are
    bit-identical only between machines with the same implementation."""
    from OpenGL import GL

    r = get_renderer(8, 8)
    r._renderer._platform.make_current()
    return f"{GL.glGetString(GL.GL_RENDERER).decode()} | {GL.glGetString(GL.GL_VERSION).decode()}"
