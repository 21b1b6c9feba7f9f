"""Typed records of the BOP format, parsed once from JSON into numpy arrays.

Vocabulary follows the BOP toolkit: ``obj_id``, ``scene_id``, ``im_id``; poses map model
coordinates to camera coordinates, ``x_cam = R @ x_model + t``, in millimetres.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ObjectInfo:
    """One entry of ``models_info.json``.

    Attributes:
        obj_id: object id.
        diameter: max distance between two model vertices, mm.
        min_xyz: (3,) min corner of the model's bounding box, mm.
        size_xyz: (3,) bounding-box extents, mm.
        symmetries_discrete: list of (4, 4) float64 transforms (t in mm) that map the model onto itself.
        symmetries_continuous: list of dicts ``{"axis": (3,), "offset": (3,) mm}``.
    """

    obj_id: int
    diameter: float
    min_xyz: np.ndarray
    size_xyz: np.ndarray
    symmetries_discrete: tuple = ()
    symmetries_continuous: tuple = ()


@dataclass(frozen=True)
class CameraParams:
    """Intrinsics of one image (``scene_camera.json`` entry), with optional extrinsics.

    ``K`` (3, 3) float64; ``depth_scale``: multiply raw depth PNG values by it to get mm.
    ``R_w2c`` (3, 3) / ``t_w2c`` (3,) mm or None; ``width``/``height`` in px (from camera.json
    or the image itself; 0 when unknown).
    """

    K: np.ndarray
    depth_scale: float
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None
    width: int = 0
    height: int = 0


@dataclass(frozen=True)
class GTInstance:
    """One ground-truth object instance in one image (``scene_gt.json`` entry)."""

    obj_id: int
    R: np.ndarray  # (3, 3) float64, model -> camera
    t: np.ndarray  # (3,) float64, mm
    inst_idx: int  # index of the instance within the image (mask file suffix)


@dataclass(frozen=True)
class GTInfo:
    """One ``scene_gt_info.json`` entry (same order as ``scene_gt.json``).

    As the BOP toolkit's ``calc_gt_info`` writes them: boxes ``(x, y, w, h)`` px with
    ``w = x_max - x_min`` (its ``calc_2d_bbox``), ``(-1, -1, -1, -1)`` when nothing is visible;
    px_count_valid = silhouette pixels with a non-zero depth measurement.
    """

    bbox_obj: tuple  # (x, y, w, h) px, whole silhouette
    bbox_visib: tuple  # (x, y, w, h) px, visible part
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


@dataclass(frozen=True)
class Target:
    """A BOP evaluation target: ``inst_count`` instances of ``obj_id`` to find in an image.

    For BOP24 detection targets (``test_targets_bop24.json``) there is no ``obj_id`` /
    ``inst_count``: they are None.
    """

    scene_id: int
    im_id: int
    obj_id: int | None = None
    inst_count: int | None = None


@dataclass(frozen=True)
class Detection:
    """One entry of a BOP default-detections JSON file (a 2D segmentation)."""

    scene_id: int
    image_id: int
    category_id: int  # = obj_id
    score: float
    bbox: tuple  # (x, y, w, h) px
    segmentation: dict = field(repr=False)  # RLE {"counts": list[int] | str, "size": [H, W]}
    time: float  # seconds the segmenter spent on this image (-1 if unknown)


@dataclass(frozen=True)
class Estimate:
    """One row of a BOP results CSV: a 6D pose estimate."""

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray  # (3, 3) float64
    t: np.ndarray  # (3,) float64, mm
    time: float  # seconds per image (same on every row of one image), -1 if unknown
