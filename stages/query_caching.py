"""Stage 2, query caching (offline, once per object model): ``query_features(...) -> QueryFeatures``.

1. ``P_Q^raw``: ``n_points_raw`` Poisson-disk samples of the model surface (Open3D, seeded),
   with the mesh's outward normals.
2. Views: the vertices of an icosphere subdivided ``icosphere_subdivisions`` times (162 for 2)
   are viewing directions; the camera looks at the model's bounding-box centre from distance
   ``diameter / object_fill`` with focal ``image_size`` px, so the diameter spans
   ``object_fill`` (50 %) of the ``image_size`` (480) image. Colour and depth are rendered
   with the shared renderer.
3. Visual features: each view's object crop (the smallest square around the rendered mask,
   exactly as targets are cropped; its object pixels normalised per ``photometric``, as the
   targets' are: ``bopbench.stages.photometric``) is resized to ``crop_size`` and encoded in batches of
   ``n_views_batch``; a sample point is visible in a view when its projected depth agrees with
   the rendered depth at its pixel within ``visibility_tol_rel * diameter``; its feature there is
   the bilinear sample of the map (= the map upsampled bilinearly to pixels, read at the point's
   pixel), L2-normalised. Per point, the weighted mean over the views where it is visible, weight
   ``|cos|`` of the angle between the surface normal and the viewing ray (``view_weight="cosine"``;
   ``"uniform"``: weight 1).
4. ``P_Q``: the points visible in >= ``min_views`` (V = 18) views, subsampled (seed 0, uniform)
   to ``n_points`` when more.
5. Geometric descriptors of the ``P_Q`` points at scales ``geo_scales`` x diameter.
   ``geo_source="views"`` (default): in every view where a point is visible, the descriptor on
   that view's visible surface only (the rendered depth back-projected to the camera frame,
   voxelised at ``geo_voxel_rel * diameter``, normals with radius ``normal_radius_rel *
   diameter`` oriented towards the camera: the surface a target's depth shows), then per point
   the weighted mean over those views with the weights of step 3. ``"model"`` (the paper's
   choice with GeDi): one descriptor on the whole-model support cloud = ``P_Q^raw`` voxelised
   at ``geo_voxel_rel * diameter``, normals oriented like the mesh normals.
6. Fusion (``bopbench.stages.fusion``): PCA of the visual part to ``len(geo_scales) * geo_dim``,
   each scale's geometric descriptor PCA'd to ``geo_dim`` (``geo_pca``; false: kept as it is, the
   paper's form); fused ``[norm(PCA(f_vis)),
   norm(f_geo)] / sqrt(2)``, unit norm, ``2 * len(geo_scales) * geo_dim`` (128) dims.
"""
from __future__ import annotations

import dataclasses
import hashlib
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bopbench.core.camera import depth_to_points, project
from bopbench.core.errors import ConfigError, DataError
from bopbench.core.mesh import Mesh, vertex_normals

from . import feature_records as rec
from .backends.base import GeometricBackend, VisualBackend
from .backends.pointcloud import estimate_normals, subsample_indices, voxel_support
from .config import QueryConfig
from .fusion import PCABasis, fit_pca, fused_features, identity_basis
from .photometric import normalized_pixels
from .target_features import crop_square, image_to_crop, rotation_averaged_features, square_box


@dataclass(frozen=True, eq=False)
class QueryFeatures:
    """The fused feature point cloud ``F_Q`` of one object model (model frame, mm).

    Attributes:
        obj_id, diameter (mm).
        points: (N, 3) float32 mm; normals: (N, 3) float32 outward unit normals.
        features: (N, D) float32 unit fused descriptors, D = 2 * n_scales * geo_dim.
        vis_pca_mean (Dv,), vis_pca_components (n_scales * geo_dim, Dv): the visual PCA.
        geo_pca_mean (n_scales, Dg), geo_pca_components (n_scales, geo_dim, Dg): per-scale PCA.
        geo_radii_mm (n_scales,), geo_voxel_mm, normal_radius_mm: geometry parameters that the
            targets reuse; crop_size: visual crop size of the views; vis_rotations: 90-degree
            rotations each view's visual map was averaged over (targets must use the same).
        view_counts (N,) int32: views in which each kept point is visible.
        n_raw: |P_Q^raw|; n_visible: points seen in >= V views (before subsampling);
        n_views: views in which the object was rendered.
        visual_backend, geometric_backend: backend names.
        seconds (total), seconds_render, seconds_visual, seconds_geometric.
    """

    obj_id: int
    diameter: float
    points: np.ndarray
    normals: np.ndarray
    features: np.ndarray
    vis_pca_mean: np.ndarray
    vis_pca_components: np.ndarray
    geo_pca_mean: np.ndarray
    geo_pca_components: np.ndarray
    geo_radii_mm: np.ndarray
    geo_voxel_mm: float
    normal_radius_mm: float
    crop_size: int
    vis_rotations: int
    view_counts: np.ndarray
    n_raw: int
    n_visible: int
    n_views: int
    visual_backend: str
    geometric_backend: str
    seconds: float
    seconds_render: float
    seconds_visual: float
    seconds_geometric: float

    @property
    def vis_pca(self) -> PCABasis:
        return PCABasis(self.vis_pca_mean, self.vis_pca_components)

    @property
    def geo_pcas(self) -> list[PCABasis]:
        return [PCABasis(m, c) for m, c in zip(self.geo_pca_mean, self.geo_pca_components)]

    def to_arrays(self) -> dict[str, np.ndarray]:
        return rec.to_arrays(self)

    @classmethod
    def from_arrays(cls, d: dict) -> "QueryFeatures":
        return rec.from_arrays(cls, d, "QueryFeatures")

    def save(self, path: str | Path) -> Path:
        """Write one uncompressed ``.npz`` (no pickle) at exactly ``path``."""
        return rec.save_npz(self, path)

    @classmethod
    def load(cls, path: str | Path) -> "QueryFeatures":
        return rec.load_npz(cls, path)

    def __eq__(self, other) -> bool:
        return rec.records_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


# ----------------------------------------------------------------------------- geometry


def viewpoints(subdivisions: int) -> np.ndarray:
    """(V, 3) float64 unit viewing directions: icosphere vertices (162 for 2 subdivisions)."""
    import trimesh

    return np.asarray(trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=1.0).vertices, dtype=np.float64)


def look_at(centre: np.ndarray, direction: np.ndarray, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera at ``centre + distance * direction`` looking at ``centre``: BOP (R, t), x_cam = R x + t."""
    z = -np.asarray(direction, dtype=np.float64)
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([0.0, 1.0, 0.0])
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    cam = np.asarray(centre, dtype=np.float64) - distance * z
    return R, -R @ cam


# Open3D's random engine is process-global: seeding and sampling hold this lock together, so
# query-caching nodes running side by side on the threaded scheduler never sample with each
# other's seed.
_O3D_RANDOM_LOCK = threading.Lock()


def poisson_samples(mesh: Mesh, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float64 Poisson-disk surface samples (Open3D, seeded) and their (n, 3) outward normals.

    Deterministic per call whatever other threads do: the seed and the sampling run under
    ``_O3D_RANDOM_LOCK`` (Open3D's seed is global to the process).
    """
    import open3d as o3d

    faces = np.asarray(mesh.faces, dtype=np.int32).reshape(-1, 3)
    if len(faces) == 0:
        raise DataError("query_features: the model has no faces; Poisson-disk sampling needs a triangle mesh")
    tm = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float64)), o3d.utility.Vector3iVector(faces)
    )
    tm.vertex_normals = o3d.utility.Vector3dVector(vertex_normals(mesh).astype(np.float64))
    with _O3D_RANDOM_LOCK:
        o3d.utility.random.seed(int(seed))
        pc = tm.sample_points_poisson_disk(number_of_points=int(n), init_factor=5)
    pts = np.asarray(pc.points, dtype=np.float64)
    nrm = np.asarray(pc.normals, dtype=np.float64)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    return pts, nrm


def _mesh_key(mesh: Mesh) -> str:
    h = hashlib.sha1(np.ascontiguousarray(mesh.vertices, dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int32).tobytes())
    if mesh.vertex_colors is not None:
        h.update(np.ascontiguousarray(mesh.vertex_colors, dtype=np.uint8).tobytes())
    return "query:" + h.hexdigest()[:20]


# ----------------------------------------------------------------------------- stage


def _check_inputs(cfg: QueryConfig, obj, renderer) -> None:
    """ConfigError / DataError for a renderer, config or object query caching cannot use."""
    S = int(cfg.image_size)
    if (renderer.width, renderer.height) != (S, S):
        raise ConfigError(f"query.image_size: the renderer is {renderer.width}x{renderer.height}; expected {S}x{S}")
    if cfg.view_weight not in ("cosine", "uniform"):
        raise ConfigError(f"query.view_weight: unknown {cfg.view_weight!r}; known: cosine, uniform")
    if cfg.geo_source not in GEO_SOURCES:
        raise ConfigError(f"query.geo_source: unknown {cfg.geo_source!r}; known: {', '.join(sorted(GEO_SOURCES))}")
    if cfg.vis_rotations not in (1, 2, 4):
        raise ConfigError(f"query.vis_rotations: must be 1, 2 or 4; got {cfg.vis_rotations!r}")
    d = float(obj.diameter)
    if not d > 0:
        raise DataError(f"query_features: obj {obj.obj_id}: diameter must be > 0 mm; got {d}")
    if len(cfg.geo_scales) == 0 or cfg.geo_dim <= 0:
        raise ConfigError("query.geo_scales / query.geo_dim: need at least one scale and geo_dim > 0")


@dataclasses.dataclass(frozen=True)
class ViewRig:
    """How the views of one object are rendered and read back (mm, the renderer's camera).

    Attributes:
        key: the mesh's key in the renderer; centre: (3,) the model's bounding-box centre (mm);
        K: (3, 3) intrinsics of the ``image_size`` square; dist: camera distance (mm); tol: depth tolerance of
        a visible sample (mm); voxel: voxel size of the views' surfaces (mm); from_views: whether per-view
        surfaces are kept for the geometric descriptors.
    """

    key: str
    centre: np.ndarray
    K: np.ndarray
    dist: float
    tol: float
    voxel: float
    from_views: bool


@dataclasses.dataclass
class QueryView:
    """One rendered view and the surface samples it sees.

    Attributes:
        idx: (m,) indices of the samples it sees; w: (m,) their weights; xy: (m, 2) their crop coordinates;
        crop: the normalised crop (dropped, None, once encoded); support: (s, 3) the view's voxelised visible
        surface and pc: (m, 3) the samples in its camera frame (per-view geometric descriptors only).
    """

    idx: np.ndarray
    w: np.ndarray
    xy: np.ndarray
    crop: np.ndarray | None
    support: np.ndarray | None = None
    pc: np.ndarray | None = None


def _view_rig(mesh: Mesh, d: float, cfg: QueryConfig) -> ViewRig:
    """The rig of one object's views (``d``: its diameter, mm)."""
    S = int(cfg.image_size)
    verts = np.asarray(mesh.vertices, dtype=np.float64)
    centre = (verts.min(0) + verts.max(0)) / 2.0
    f = float(S)
    K = np.array([[f, 0.0, (S - 1) / 2.0], [0.0, f, (S - 1) / 2.0], [0.0, 0.0, 1.0]])
    return ViewRig(_mesh_key(mesh), centre, K, f * d / (cfg.object_fill * S), cfg.visibility_tol_rel * d,
                   cfg.geo_voxel_rel * d, cfg.geo_source == "views")


def _view_of(out, R, t, pts_raw, nrm_raw, rig: ViewRig, cfg: QueryConfig) -> QueryView | None:
    """The samples one rendered view sees (None: none), their weights, crop and crop coordinates."""
    S = int(cfg.image_size)
    depth = out.depth
    obj_mask = depth > 0
    pc = pts_raw @ R.T + t
    uv = project(pc, rig.K)
    iu, iv = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    inb = (iu >= 0) & (iu < S) & (iv >= 0) & (iv < S) & (pc[:, 2] > 0)
    zr = np.zeros(len(pts_raw), np.float32)
    zr[inb] = depth[iv[inb], iu[inb]]
    vis = inb & (zr > 0) & (np.abs(pc[:, 2] - zr) < rig.tol)
    idx = np.nonzero(vis)[0]
    if len(idx) == 0:
        return None
    if cfg.view_weight == "cosine":
        ray = pc[idx] / np.linalg.norm(pc[idx], axis=1, keepdims=True)
        w = np.abs(np.einsum("ij,ij->i", nrm_raw[idx] @ R.T, ray))
    else:
        w = np.ones(len(idx))
    box = square_box(obj_mask)
    return QueryView(idx=idx, w=w, xy=image_to_crop(uv[idx], box, cfg.crop_size),
                     crop=crop_square(normalized_pixels(out.color, obj_mask, cfg.photometric), box, cfg.crop_size),
                     pc=pc[idx])


def _render_views(renderer, rig: ViewRig, pts_raw, nrm_raw, cfg: QueryConfig):
    """``(views, n_views, render seconds, geometric seconds)``: every viewpoint rendered, with the
    samples it sees (:class:`QueryView`) and, for per-view geometric descriptors, the view's voxelised
    visible surface (``support``) and the samples in its frame (``pc``).

    Every view is rendered first, the backbone and the geometric backend run after: interleaving
    EGL rendering with OpenMP/torch calls makes the first parallel call after each render wait
    ~0.1 s for its thread pool on a loaded CPU."""
    t_render = t_geo = 0.0
    n_views = 0
    views: list[QueryView] = []
    for direction in viewpoints(cfg.icosphere_subdivisions):
        R, t = look_at(rig.centre, direction, rig.dist)
        ta = time.perf_counter()
        out = renderer.render([(rig.key, R, t)], rig.K, color=True, depth=True)
        t_render += time.perf_counter() - ta
        if not (out.depth > 0).any():
            continue
        n_views += 1
        view = _view_of(out, R, t, pts_raw, nrm_raw, rig, cfg)
        if view is None:
            continue
        if rig.from_views:  # the view's visible surface, voxelised like a target's depth cloud (camera frame)
            tg = time.perf_counter()
            vpts, _ = depth_to_points(out.depth, rig.K, out.depth > 0)
            view.support = vpts[voxel_support(vpts, rig.voxel)]
            t_geo += time.perf_counter() - tg
        else:
            view.pc = None
        views.append(view)
    return views, n_views, t_render, t_geo


def _encode_views(views: list[QueryView], visual, cfg: QueryConfig, acc, wsum, counts) -> None:
    """Visual features of the views' samples, in batches of ``n_views_batch`` crops, accumulated
    (weighted) into ``acc`` / ``wsum`` / ``counts`` per sample; each view's crop is dropped once used."""
    for b in range(0, len(views), max(1, int(cfg.n_views_batch))):
        batch = views[b : b + max(1, int(cfg.n_views_batch))]
        fmap = rotation_averaged_features(visual, np.stack([v.crop for v in batch]), int(cfg.vis_rotations))
        feats = visual.features_at(fmap, (cfg.crop_size, cfg.crop_size), [v.xy for v in batch])
        for v, fv in zip(batch, feats):
            acc[v.idx] += v.w[:, None] * fv
            wsum[v.idx] += v.w
            counts[v.idx] += 1
            v.crop = None


def _geo_from_views(keep, views, wsum, pts_raw, nrm_raw, radii, voxel, normal_radius, geometric) -> list:
    """``geo_source="views"`` (default): per view, descriptors of the kept samples it sees on its
    voxelised visible surface, averaged with the visual weights."""
    n_raw = len(pts_raw)
    keep_set = np.zeros(n_raw, bool)
    keep_set[keep] = True
    geo_acc = [np.zeros((n_raw, geometric.dim), np.float64) for _ in radii]
    for v in views:
        sel = keep_set[v.idx]  # descriptors only where needed
        if not sel.any():
            continue
        sup_n = estimate_normals(v.support, normal_radius, towards=np.zeros(3))
        for s_i, f in enumerate(geometric.describe_scales(v.support, sup_n, v.pc[sel], radii)):
            geo_acc[s_i][v.idx[sel]] += v.w[sel, None] * f
    return [(a[keep] / wsum[keep, None]).astype(np.float32) for a in geo_acc]


def _geo_from_model(keep, views, wsum, pts_raw, nrm_raw, radii, voxel, normal_radius, geometric) -> list:
    """``geo_source="model"``: descriptors of the kept samples on the voxelised whole-model cloud."""
    sup_idx = voxel_support(pts_raw, voxel)
    support = pts_raw[sup_idx]
    sup_n = estimate_normals(support, normal_radius, reference_normals=nrm_raw[sup_idx])
    return geometric.describe_scales(support, sup_n, pts_raw[keep], radii)


GEO_SOURCES = {"views": _geo_from_views, "model": _geo_from_model}
"""``query.geo_source`` → the function computing the geometric descriptors of the kept samples."""


def _kept_samples(counts: np.ndarray, wsum: np.ndarray, cfg: QueryConfig, obj, n_views: int) -> tuple:
    """``(keep, n_visible)``: P_Q, the samples seen in >= V views (subsampled to ``cfg.n_points``), and how
    many were seen (DataError when too few)."""
    seen = np.nonzero((counts >= cfg.min_views) & (wsum > 0))[0]
    n_visible = int(len(seen))
    if n_visible < max(3, len(cfg.geo_scales) * cfg.geo_dim // 8):
        raise DataError(
            f"query_features: obj {obj.obj_id}: only {n_visible} of {len(counts)} surface samples are visible in "
            f">= {cfg.min_views} of {n_views} views (check the model's scale/units and query.visibility_tol_rel)"
        )
    return seen[subsample_indices(n_visible, cfg.n_points, seed=0)], n_visible


def _fused(f_vis: np.ndarray, f_geo: list, visual, geometric, cfg: QueryConfig) -> tuple:
    """PCA + fusion: ``(fused features, visual PCA basis, geometric PCA bases)``."""
    vis_pca = fit_pca(f_vis, len(cfg.geo_scales) * cfg.geo_dim, what=f"{visual.name} visual features")
    what = f"{geometric.name} descriptors"
    geo_pcas = [fit_pca(g, cfg.geo_dim, what=what) if cfg.geo_pca else identity_basis(g.shape[1], cfg.geo_dim, what)
                for g in f_geo]
    return fused_features(f_vis, f_geo, vis_pca, geo_pcas), vis_pca, geo_pcas


def query_features(
    mesh: Mesh,
    obj,
    cfg: QueryConfig,
    visual: VisualBackend,
    geometric: GeometricBackend,
    renderer,
) -> QueryFeatures:
    """Build ``F_Q`` for one object model (see the module docstring for the steps).

    Args:
        mesh: the model (mm, vertex colours used by the renderer).
        obj: its ``ObjectInfo`` (``obj_id``, ``diameter`` mm).
        cfg: QueryConfig. visual / geometric: feature backends.
        renderer: a ``bopbench.core.renderer.Renderer`` of size ``cfg.image_size`` squared.

    Raises:
        ConfigError: renderer size or dimensions inconsistent with the config.
        DataError: the model cannot be sampled or too few points are visible in >= V views.
    """
    t0 = time.perf_counter()
    _check_inputs(cfg, obj, renderer)
    d = float(obj.diameter)

    pts_raw, nrm_raw = poisson_samples(mesh, cfg.n_points_raw)
    n_raw = len(pts_raw)

    # ---- views: render, crop, encode, back-project
    rig = _view_rig(mesh, d, cfg)
    renderer.add_mesh(rig.key, mesh)
    voxel = rig.voxel
    normal_radius = cfg.normal_radius_rel * d
    radii = np.asarray([s * d for s in cfg.geo_scales], dtype=np.float32)
    acc = np.zeros((n_raw, visual.dim), np.float64)
    wsum = np.zeros(n_raw, np.float64)
    counts = np.zeros(n_raw, np.int32)

    views, n_views, t_render, t_geo = _render_views(renderer, rig, pts_raw, nrm_raw, cfg)
    ta = time.perf_counter()
    _encode_views(views, visual, cfg, acc, wsum, counts)
    t_visual = time.perf_counter() - ta

    keep, n_visible = _kept_samples(counts, wsum, cfg, obj, n_views)
    f_vis = (acc[keep] / wsum[keep, None]).astype(np.float32)

    # ---- geometric descriptors from the voxelised raw cloud
    tg = time.perf_counter()
    f_geo = GEO_SOURCES[cfg.geo_source](keep, views, wsum, pts_raw, nrm_raw, radii, voxel, normal_radius, geometric)
    t_geo += time.perf_counter() - tg

    feats, vis_pca, geo_pcas = _fused(f_vis, f_geo, visual, geometric, cfg)

    return QueryFeatures(
        obj_id=int(obj.obj_id),
        diameter=d,
        points=pts_raw[keep].astype(np.float32),
        normals=nrm_raw[keep].astype(np.float32),
        features=feats,
        vis_pca_mean=vis_pca.mean,
        vis_pca_components=vis_pca.components,
        geo_pca_mean=np.stack([p.mean for p in geo_pcas]),
        geo_pca_components=np.stack([p.components for p in geo_pcas]),
        geo_radii_mm=radii,
        geo_voxel_mm=float(voxel),
        normal_radius_mm=float(normal_radius),
        crop_size=int(cfg.crop_size),
        vis_rotations=int(cfg.vis_rotations),
        view_counts=counts[keep].astype(np.int32),
        n_raw=int(n_raw),
        n_visible=n_visible,
        n_views=int(n_views),
        visual_backend=str(visual.name),
        geometric_backend=str(geometric.name),
        seconds=time.perf_counter() - t0,
        seconds_render=t_render,
        seconds_visual=t_visual,
        seconds_geometric=t_geo,
    )
