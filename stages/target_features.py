"""Stage 3, target features (online, per candidate mask): ``target_features(...) -> TargetFeatures``.

Sparse mode (FreeZeV2): a ``grid_size`` x ``grid_size`` (16 x 16) grid of patches over the
smallest square box enclosing the mask (the box may leave the image: pixels outside are zero
padding); the patch centres that fall inside the mask with valid depth (<= 256) are
back-projected (``P_T^sparse``, camera frame, mm). One forward pass of the visual backbone over
the crop (resized to ``crop_size``; background outside the mask blacked out when
``mask_background``, as the query's renders have a black background) gives their visual
features (bilinear samples of the dense map at the patch centres). ``P_T^dense``: the masked
depth back-projected, outliers dropped (``|z - median z| > depth_outlier_rel * diameter``; not
in the paper, which filters nothing: ``depth_outlier_rel = 0``), deterministically subsampled to
``n_dense_points``. Geometric descriptors of the feature points come from their neighbourhoods in
a support cloud: ``geo_support = "voxel"`` (default) the masked depth cloud (all valid pixels,
the superset of ``P_T^dense``) voxelised at the query's voxel size (so that query and target
support clouds have the same density); ``"dense"`` (the paper, L478-479) ``P_T^dense`` itself.
Normals are estimated with the query's normal radius and oriented towards the camera, radii =
the query's (diameter x scales). The query's PCA bases and the same fusion give the fused
descriptors.

Dense mode (FreeZe-style baseline, ``mode == "dense"``): every masked pixel with valid depth
(outliers dropped, subsampled to ``dense_max_points``) is a feature point, with visual features
read from the bilinearly upsampled map.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from bopbench.core.camera import backproject
from bopbench.core.errors import DataError

from . import feature_records as rec
from .backends.base import GeometricBackend, VisualBackend
from .backends.pointcloud import estimate_normals, subsample_indices, voxel_support
from .config import TargetConfig
from .fusion import fused_features
from .photometric import normalized_pixels
from .threads import torch_threads


class EmptyTargetError(DataError):
    """A candidate mask yields too few usable points (empty mask, no valid depth, ...)."""


# ----------------------------------------------------------------------------- crops


def square_box(mask: np.ndarray) -> tuple[int, int, int]:
    """Smallest axis-aligned square (x0, y0, side) px enclosing the True pixels of (H, W) ``mask``.

    The square is centred on the mask's bounding box and may extend past the image border.
    """
    return window_square(*mask_window(mask))


def window_square(rows: slice, cols: slice) -> tuple[int, int, int]:
    """:func:`square_box` of a mask whose bounding box is ``(rows, cols)`` (:func:`mask_window`)."""
    x_min, x_max, y_min, y_max = cols.start, cols.stop - 1, rows.start, rows.stop - 1
    side = max(x_max - x_min + 1, y_max - y_min + 1)
    x0 = int(np.floor((x_min + x_max + 1 - side) / 2.0))
    y0 = int(np.floor((y_min + y_max + 1 - side) / 2.0))
    return x0, y0, side


def mask_window(mask: np.ndarray, empty: str = "target_features: the mask is empty") -> tuple[slice, slice]:
    """(rows, cols) slices of the bounding box of the True pixels of (H, W) ``mask`` (EmptyTargetError with
    the message ``empty`` if none).

    The per-candidate work runs on this window, not on the whole image (same results, a fraction of the pixels).
    """
    rows = np.flatnonzero(mask.any(axis=1))
    if len(rows) == 0:
        raise EmptyTargetError(empty)
    cols = np.flatnonzero(mask.any(axis=0))
    return slice(int(rows[0]), int(rows[-1]) + 1), slice(int(cols[0]), int(cols[-1]) + 1)


def crop_square(image: np.ndarray, box: tuple[int, int, int], size: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Cut the square ``box`` = (x0, y0, side) from (H, W, C) ``image`` (zero padding outside), resize to ``size``.

    ``mask``: (H, W) bool or None; given, the pixels outside it are blacked out first (the crop of
    ``image * mask[..., None]``, computed on the box only).
    """
    import cv2

    x0, y0, side = box
    H, W = image.shape[:2]
    canvas = np.zeros((side, side) + image.shape[2:], dtype=image.dtype)
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + side, W), min(y0 + side, H)
    if xb > xa and yb > ya:
        part = image[ya:yb, xa:xb]
        if mask is not None:
            m = mask[ya:yb, xa:xb]
            part = part * (m[..., None] if part.ndim == 3 else m)
        canvas[ya - y0 : yb - y0, xa - x0 : xb - x0] = part
    interp = cv2.INTER_AREA if side > size else cv2.INTER_LINEAR
    return cv2.resize(canvas, (size, size), interpolation=interp)


def image_to_crop(uv: np.ndarray, box: tuple[int, int, int], size: int) -> np.ndarray:
    """(N, 2) image pixel coordinates -> (N, 2) continuous coordinates in the resized crop."""
    x0, y0, side = box
    s = size / float(side)
    return (np.asarray(uv, dtype=np.float64) - np.array([x0, y0]) + 0.5) * s - 0.5


def rotation_averaged_features(visual: VisualBackend, crops: np.ndarray, n_rot: int):
    """Dense maps of (B, S, S, 3) square crops, averaged over ``n_rot`` in {1, 2, 4} rotations by 90 deg.

    Each rotated copy's map is rotated back before averaging (exact cell alignment for square
    inputs), so the result is aligned with the unrotated crop; ``n_rot = 1`` is one plain pass.
    """
    import torch

    if n_rot not in (1, 2, 4):
        raise DataError(f"vis_rotations: must be 1, 2 or 4; got {n_rot}")
    if n_rot == 1:
        return visual.dense_features(crops)
    ks = range(0, 4, 4 // n_rot)
    batch = np.concatenate([np.rot90(crops, k, axes=(1, 2)) for k in ks])
    fm = visual.dense_features(np.ascontiguousarray(batch))
    fm = fm.reshape(n_rot, len(crops), *fm.shape[1:])
    return sum(torch.rot90(fm[i], -k, dims=(2, 3)) for i, k in enumerate(ks)) / n_rot


# ----------------------------------------------------------------------------- result


@dataclass(frozen=True, eq=False)
class TargetFeatures:
    """Fused feature point cloud of one candidate mask, camera frame.

    Attributes:
        points: (M, 3) float32 mm, the feature points (``P_T^sparse`` in sparse mode).
        uv: (M, 2) int32 pixels (u, v) of the feature points.
        features: (M, D) float32 unit fused descriptors (D = the query's).
        dense_points: (N_dense, 3) float32 mm, ``P_T^dense`` (for ICP).
        box: (3,) int32 square crop (x0, y0, side) px.
        obj_id: the query object's id; mode: "sparse" | "dense".
        n_sparse: M; n_dense: N_dense; seconds: wall time of the stage, with its parts
        seconds_visual (crop + forward + sampling) and seconds_geometric (normals + descriptors).
    """

    points: np.ndarray
    uv: np.ndarray
    features: np.ndarray
    dense_points: np.ndarray
    box: np.ndarray
    obj_id: int
    mode: str
    n_sparse: int
    n_dense: int
    seconds: float
    seconds_visual: float
    seconds_geometric: float

    def to_arrays(self) -> dict[str, np.ndarray]:
        return rec.to_arrays(self)

    @classmethod
    def from_arrays(cls, d: dict) -> "TargetFeatures":
        return rec.from_arrays(cls, d, "TargetFeatures")

    def __eq__(self, other) -> bool:
        return rec.records_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


# ----------------------------------------------------------------------------- stage


def _as_mask(mask, shape) -> np.ndarray:
    if hasattr(mask, "mask_rle"):  # a segmentation_ingestion.Candidate
        from bopbench.core.rle import rle_to_mask

        mask = rle_to_mask(mask.mask_rle)
    m = np.asarray(mask)
    if m.shape != shape:
        raise DataError(f"target_features: mask shape {m.shape} does not match the depth map {shape}")
    return m.astype(bool)


def target_features(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    mask,
    query,
    cfg: TargetConfig,
    visual: VisualBackend,
    geometric: GeometricBackend,
) -> TargetFeatures:
    """Fused features of one candidate.

    Args:
        rgb: (H, W, 3) uint8 image.
        depth_mm: (H, W) float32 z-depth, mm, 0 = missing.
        K: (3, 3) intrinsics.
        mask: (H, W) bool candidate mask (or a Candidate with ``mask_rle``).
        query: the object's ``QueryFeatures`` (PCA bases, radii, voxel size, diameter).
        cfg: TargetConfig. visual / geometric: the backends the query was built with.

    Raises:
        EmptyTargetError: empty mask, no valid depth inside it, or fewer than ``cfg.min_points``
            feature points.
    """
    t0 = time.perf_counter()
    rgb = np.asarray(rgb)
    depth = np.asarray(depth_mm, dtype=np.float32)
    _check_inputs(rgb, depth, cfg, query, visual, geometric)
    m = _as_mask(mask, depth.shape)
    window = mask_window(m, f"target_features: obj {query.obj_id}: the candidate mask is empty")
    valid = _valid_depth(m, depth, cfg, query, window)

    # P_T^dense
    vs, us = np.nonzero(valid[window])  # row-major, as over the whole image
    vs, us = vs + window[0].start, us + window[1].start
    pts_all = backproject(np.stack([us, vs], axis=1), depth[vs, us], K)
    dense = pts_all[subsample_indices(len(us), cfg.n_dense_points, seed=0)].astype(np.float32)

    box = window_square(*window)
    uv = FEATURE_PIXELS[cfg.mode](valid, us, vs, box, cfg)
    if len(uv) < cfg.min_points:
        raise EmptyTargetError(
            f"target_features: obj {query.obj_id}: {len(uv)} feature points with valid depth in the mask "
            f"(mode {cfg.mode}); need >= {cfg.min_points}"
        )
    pts = backproject(uv, depth[uv[:, 1], uv[:, 0]], K).astype(np.float32)

    t1 = time.perf_counter()
    f_vis = _visual_features(rgb, m, box, uv, cfg, visual)
    t2 = time.perf_counter()
    f_geo = _geometric_features(pts_all if cfg.geo_support == "voxel" else None, dense, pts, query, geometric)
    t3 = time.perf_counter()

    feats = fused_features(f_vis, f_geo, query.vis_pca, query.geo_pcas)
    return TargetFeatures(
        points=pts,
        uv=uv.astype(np.int32),
        features=feats,
        dense_points=dense,
        box=np.asarray(box, dtype=np.int32),
        obj_id=int(query.obj_id),
        mode=cfg.mode,
        n_sparse=int(len(pts)),
        n_dense=int(len(dense)),
        seconds=time.perf_counter() - t0,
        seconds_visual=t2 - t1,
        seconds_geometric=t3 - t2,
    )


def _check_inputs(rgb, depth, cfg: TargetConfig, query, visual, geometric) -> None:
    """DataError for inputs the target features cannot be made from, or not like the query's."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or rgb.shape[:2] != depth.shape:
        raise DataError(f"target_features: rgb must be (H, W, 3) uint8 matching depth {depth.shape}; got {rgb.shape} {rgb.dtype}")
    if cfg.mode not in FEATURE_PIXELS:
        raise DataError(f"target.mode: unknown mode {cfg.mode!r}; known: {', '.join(sorted(FEATURE_PIXELS))}")
    if cfg.geo_support not in ("voxel", "dense"):
        raise DataError(f"target.geo_support: unknown {cfg.geo_support!r}; known: dense, voxel")
    if visual.name != query.visual_backend or geometric.name != query.geometric_backend:
        raise DataError(
            f"target_features: backends ({visual.name}, {geometric.name}) differ from the query's "
            f"({query.visual_backend}, {query.geometric_backend}) for obj {query.obj_id}"
        )
    q_rot = int(getattr(query, "vis_rotations", 1))
    if int(cfg.vis_rotations) != q_rot:
        raise DataError(
            f"target.vis_rotations = {cfg.vis_rotations} differs from the query's query.vis_rotations = {q_rot} "
            f"(obj {query.obj_id}); set both to the same value"
        )


def _valid_depth(m: np.ndarray, depth: np.ndarray, cfg: TargetConfig, query, window) -> np.ndarray:
    """(H, W) bool: mask pixels with depth, within ``depth_outlier_rel`` diameters of its median when
    ``depth_outlier_rel > 0`` (EmptyTargetError for a mask without depth). ``window``: :func:`mask_window` of the non-empty ``m``; only its
    pixels are looked at."""
    d = float(query.diameter)
    dw = depth[window]
    vw = m[window] & np.isfinite(dw) & (dw > 0)
    if not vw.any():
        raise EmptyTargetError(f"target_features: obj {query.obj_id}: no valid depth inside the mask ({int(m.sum())} px)")
    if cfg.depth_outlier_rel > 0:  # 0: no filter (the paper's)
        z_med = float(np.median(dw[vw]))
        vw &= np.abs(dw - z_med) <= cfg.depth_outlier_rel * d
    valid = np.zeros(m.shape, dtype=bool)
    valid[window] = vw
    return valid


def _grid_pixels(valid, us, vs, box, cfg: TargetConfig) -> np.ndarray:
    """``mode="sparse"`` (the paper): the centres of a grid_size x grid_size grid over the square box
    that have valid depth, (N, 2) (u, v)."""
    H, W = valid.shape
    x0, y0, side = box
    g = cfg.grid_size
    c = x0 - 0.5 + (np.arange(g) + 0.5) * side / g
    r = y0 - 0.5 + (np.arange(g) + 0.5) * side / g
    cu, cv = np.meshgrid(np.round(c).astype(np.int64), np.round(r).astype(np.int64))
    cu, cv = cu.ravel(), cv.ravel()
    inside = (cu >= 0) & (cu < W) & (cv >= 0) & (cv < H)
    cu, cv = cu[inside], cv[inside]
    keep = valid[cv, cu]
    return np.stack([cu[keep], cv[keep]], axis=1)


def _dense_pixels(valid, us, vs, box, cfg: TargetConfig) -> np.ndarray:
    """``mode="dense"`` (FreeZe-style): up to dense_max_points of the valid pixels, (N, 2) (u, v)."""
    sel = subsample_indices(len(us), cfg.dense_max_points, seed=1)
    return np.stack([us[sel], vs[sel]], axis=1)


FEATURE_PIXELS = {"sparse": _grid_pixels, "dense": _dense_pixels}
"""``target.mode`` → the function choosing the feature pixels."""


def _visual_features(rgb, m, box, uv, cfg: TargetConfig, visual) -> np.ndarray:
    """Visual features at ``uv``: one forward pass over the (masked) square crop, its object pixels
    normalised per ``cfg.photometric`` (``stages.photometric``, as the query's views are)."""
    img = normalized_pixels(rgb, m, cfg.photometric)  # "none": rgb itself; else only the mask's pixels change
    crop = crop_square(img, box, cfg.crop_size, m if cfg.mask_background else None)
    with torch_threads(1):  # one small batch per candidate: robust on a shared CPU (see stages.threads)
        fmap = rotation_averaged_features(visual, crop[None], cfg.vis_rotations)
        (f_vis,) = visual.features_at(fmap, (cfg.crop_size, cfg.crop_size), [image_to_crop(uv, box, cfg.crop_size)])
    return f_vis


def _geometric_features(pts_all, dense, pts, query, geometric) -> list:
    """Geometric descriptors of ``pts`` at the query's radii, from neighbourhoods in the support cloud: ``pts_all``
    (every valid masked pixel) voxelised at the query's voxel size, or ``dense`` (P_T^dense) when ``pts_all`` is
    None."""
    support = dense if pts_all is None else pts_all[voxel_support(pts_all, query.geo_voxel_mm)]
    normals = estimate_normals(support, query.normal_radius_mm, towards=np.zeros(3))
    return geometric.describe_scales(support, normals, pts, query.geo_radii_mm)
