"""Write the BOP file format: the JSON annotation files, depth/mask/colour images.

Layout of the JSON files follows the BOP toolkit's writer so the files read by the official
loaders (and diff cleanly against official ones): a top-level dict is written one entry per
line, keys are the string form of integer ids sorted numerically, and every value is a JSON
object with sorted keys; a top-level list is written one element per line. Floats are written
with Python's shortest round-trip representation, so the same data writes the same bytes.

Units: poses in mm (``x_cam = R @ x_model + t``), ``depth_scale`` in mm per raw depth unit
(``depth_mm = raw * depth_scale``), images ``(H, W, 3)`` uint8 RGB or ``(H, W)`` uint8 gray.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import cv2
import numpy as np

from bopbench.core.errors import DataError
from bopbench.datasets.types import CameraParams, GTInfo, GTInstance, ObjectInfo, Target

# PNG compression level used for every PNG we write (fixed so the bytes are reproducible).
PNG_COMPRESSION = 3
# JPEG quality for rgb written as .jpg.
JPEG_QUALITY = 95
# Largest raw value a 16-bit depth PNG can hold.
MAX_DEPTH_RAW = 65535


# ---------------------------------------------------------------------------------------------
# JSON
# ---------------------------------------------------------------------------------------------

def _plain(value):
    """Convert numpy scalars/arrays (recursively) into JSON-serialisable Python values."""
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()] if value.ndim else _plain(value.item())
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        if not math.isfinite(f):
            raise DataError(f"cannot write non-finite number {f!r} to a BOP JSON file")
        return f
    return value


def _sort_key(key) -> tuple:
    """Sort integer-like keys numerically, anything else after them as strings."""
    s = str(key)
    try:
        return (0, int(s), s)
    except ValueError:
        return (1, 0, s)


def bop_json_text(content) -> str:
    """Serialise ``content`` (dict or list) in the BOP toolkit's one-entry-per-line layout.

    Args:
        content: a dict keyed by ids (ints or int strings) or a list of JSON-able records.
    Returns:
        The file text (no trailing newline, as the BOP toolkit writes it).
    """
    if isinstance(content, Mapping):
        items = sorted(content.items(), key=lambda kv: _sort_key(kv[0]))
        lines = [f'  "{k}": {json.dumps(_plain(v), sort_keys=True)}' for k, v in items]
        return "{\n" + ",\n".join(lines) + ("\n" if lines else "") + "}"
    if isinstance(content, (list, tuple)):
        lines = [f"  {json.dumps(_plain(v), sort_keys=True)}" for v in content]
        return "[\n" + ",\n".join(lines) + ("\n" if lines else "") + "]"
    return json.dumps(_plain(content), sort_keys=True)


def write_json(path: Path | str, content) -> Path:
    """Write ``content`` as a BOP-layout JSON file (see :func:`bop_json_text`); makes parent dirs."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(bop_json_text(content), encoding="utf-8")
    return path


def _floats(a, n: int, what: str) -> list[float]:
    arr = np.asarray(a, dtype=np.float64).reshape(-1)
    if arr.size != n:
        raise DataError(f"{what}: expected {n} numbers, got {arr.size}")
    return [float(x) for x in arr]


def models_info_record(obj: ObjectInfo) -> dict:
    """The ``models_info.json`` value of one object (mm; symmetries as 16-number row-major lists)."""
    min_xyz = _floats(obj.min_xyz, 3, f"obj {obj.obj_id} min_xyz")
    size_xyz = _floats(obj.size_xyz, 3, f"obj {obj.obj_id} size_xyz")
    rec = {
        "diameter": float(obj.diameter),
        "min_x": min_xyz[0], "min_y": min_xyz[1], "min_z": min_xyz[2],
        "size_x": size_xyz[0], "size_y": size_xyz[1], "size_z": size_xyz[2],
    }
    if len(obj.symmetries_discrete):
        rec["symmetries_discrete"] = [
            _floats(S, 16, f"obj {obj.obj_id} symmetries_discrete[{i}]")
            for i, S in enumerate(obj.symmetries_discrete)
        ]
    if len(obj.symmetries_continuous):
        rec["symmetries_continuous"] = [
            {"axis": _floats(s["axis"], 3, f"obj {obj.obj_id} symmetries_continuous[{i}].axis"),
             "offset": _floats(s.get("offset", (0.0, 0.0, 0.0)), 3,
                               f"obj {obj.obj_id} symmetries_continuous[{i}].offset")}
            for i, s in enumerate(obj.symmetries_continuous)
        ]
    return rec


def write_models_info(path: Path | str, objects: Mapping[int, ObjectInfo]) -> Path:
    """Write ``models_info.json``: ``{"<obj_id>": {diameter, min_x.., size_x.., symmetries_*}}``."""
    return write_json(path, {int(oid): models_info_record(o) for oid, o in objects.items()})


def scene_camera_record(cam: CameraParams) -> dict:
    """One ``scene_camera.json`` value: ``cam_K`` (9, row-major), ``depth_scale``, optional w2c pose."""
    if not (float(cam.depth_scale) > 0):
        raise DataError(f"depth_scale must be > 0 (mm per raw depth unit), got {cam.depth_scale}")
    rec = {"cam_K": _floats(cam.K, 9, "cam_K"), "depth_scale": float(cam.depth_scale)}
    if cam.R_w2c is not None:
        rec["cam_R_w2c"] = _floats(cam.R_w2c, 9, "cam_R_w2c")
    if cam.t_w2c is not None:
        rec["cam_t_w2c"] = _floats(cam.t_w2c, 3, "cam_t_w2c")
    return rec


def write_scene_camera(path: Path | str, cameras: Mapping[int, CameraParams]) -> Path:
    """Write ``scene_camera.json`` for one scene: ``{"<im_id>": {cam_K, depth_scale, [cam_R_w2c, cam_t_w2c]}}``.

    ``width``/``height`` of :class:`CameraParams` are not part of this file (see camera.json).
    """
    return write_json(path, {int(im): scene_camera_record(c) for im, c in cameras.items()})


def gt_record(gt: GTInstance) -> dict:
    """One ``scene_gt.json`` instance: ``cam_R_m2c`` (9, row-major), ``cam_t_m2c`` (3, mm), ``obj_id``."""
    return {
        "cam_R_m2c": _floats(gt.R, 9, f"obj {gt.obj_id} cam_R_m2c"),
        "cam_t_m2c": _floats(gt.t, 3, f"obj {gt.obj_id} cam_t_m2c"),
        "obj_id": int(gt.obj_id),
    }


def write_scene_gt(path: Path | str, gt: Mapping[int, Sequence[GTInstance]]) -> Path:
    """Write ``scene_gt.json``: ``{"<im_id>": [instance, ...]}`` in the order given.

    The list order is the instance index (the ``_{inst:06d}`` suffix of mask files); the
    ``inst_idx`` field of :class:`GTInstance` is not stored (it is the position).
    """
    return write_json(path, {int(im): [gt_record(g) for g in insts] for im, insts in gt.items()})


def gt_info_record(info: GTInfo) -> dict:
    """One ``scene_gt_info.json`` entry (bboxes ``[x, y, w, h]`` px, pixel counts, visib_fract)."""
    return {
        "bbox_obj": [int(v) for v in _floats(info.bbox_obj, 4, "bbox_obj")],
        "bbox_visib": [int(v) for v in _floats(info.bbox_visib, 4, "bbox_visib")],
        "px_count_all": int(info.px_count_all),
        "px_count_valid": int(info.px_count_valid),
        "px_count_visib": int(info.px_count_visib),
        "visib_fract": float(info.visib_fract),
    }


def write_scene_gt_info(path: Path | str, info: Mapping[int, Sequence[GTInfo]]) -> Path:
    """Write ``scene_gt_info.json``: ``{"<im_id>": [info, ...]}`` (same order as scene_gt.json)."""
    return write_json(path, {int(im): [gt_info_record(i) for i in infos] for im, infos in info.items()})


def write_targets(path: Path | str, targets: Iterable[Target]) -> Path:
    """Write a targets file (``test_targets_bop19.json`` / ``test_targets_bop24.json``).

    BOP19 targets (``obj_id``/``inst_count`` set) are written as
    ``{"im_id", "inst_count", "obj_id", "scene_id"}``; BOP24 targets (both None) as
    ``{"im_id", "scene_id"}``. Order is kept as given.
    """
    recs = []
    for i, t in enumerate(targets):
        rec = {"im_id": int(t.im_id), "scene_id": int(t.scene_id)}
        if t.obj_id is not None:
            rec["obj_id"] = int(t.obj_id)
        if t.inst_count is not None:
            if t.obj_id is None:
                raise DataError(f"{path}: target {i} has inst_count but no obj_id")
            rec["inst_count"] = int(t.inst_count)
        recs.append(rec)
    return write_json(path, recs)


def write_camera_json(path: Path | str, K, width: int, height: int, depth_scale: float) -> Path:
    """Write the dataset-level ``camera.json`` (``cx, cy, depth_scale, fx, fy, height, width``).

    Args:
        K: (3, 3) intrinsics, px. Skew is not representable in camera.json and must be 0.
        width, height: image size, px.
        depth_scale: mm per raw depth unit, > 0.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DataError(f"{path}: K must be (3, 3), got shape {K.shape}")
    if not depth_scale > 0:
        raise DataError(f"{path}: depth_scale must be > 0, got {depth_scale}")
    return write_json(path, {
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "depth_scale": float(depth_scale),
        "fx": float(K[0, 0]), "fy": float(K[1, 1]), "height": int(height), "width": int(width),
    })


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------

def _imwrite(path: Path, img: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    ext = path.suffix.lower()
    if ext == ".png":
        params = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION]
    elif ext in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    elif ext in (".tif", ".tiff"):
        params = []
    else:
        raise DataError(f"{path}: unsupported image extension {ext!r} (expected .png, .jpg or .tif)")
    if not cv2.imwrite(str(path), img, params):
        raise DataError(f"{path}: OpenCV could not write the image")
    return path


def write_rgb(path: Path | str, img: np.ndarray) -> Path:
    """Write a colour ``(H, W, 3)`` uint8 RGB image or a gray ``(H, W)`` uint8 image.

    The format follows the extension (.png lossless; .jpg quality ``JPEG_QUALITY``; .tif).
    """
    path = Path(path)
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise DataError(f"{path}: image must be uint8, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = np.ascontiguousarray(img[:, :, ::-1])  # RGB -> BGR for OpenCV
    elif img.ndim != 2:
        raise DataError(f"{path}: image must be (H, W, 3) or (H, W), got shape {img.shape}")
    return _imwrite(path, img)


def depth_to_raw(depth_mm: np.ndarray, depth_scale: float, path: object = "depth") -> np.ndarray:
    """Quantise a float depth map (mm, 0 = missing) to raw uint16: ``round(depth_mm / depth_scale)``.

    Raises DataError on non-finite or negative depth, or depth that overflows 16 bits.
    """
    if not depth_scale > 0:
        raise DataError(f"{path}: depth_scale must be > 0 (mm per raw unit), got {depth_scale}")
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2:
        raise DataError(f"{path}: depth must be (H, W), got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise DataError(f"{path}: depth has NaN/Inf values; use 0 for missing depth")
    if d.size and d.min() < 0:
        raise DataError(f"{path}: depth has negative values (min {d.min():.3f} mm)")
    raw = np.rint(d / depth_scale)
    if raw.size and raw.max() > MAX_DEPTH_RAW:
        raise DataError(
            f"{path}: depth {d.max():.1f} mm / depth_scale {depth_scale} = {raw.max():.0f} "
            f"overflows 16 bits (max {MAX_DEPTH_RAW}); use a larger depth_scale")
    return raw.astype(np.uint16)


def write_depth_png(path: Path | str, depth_mm: np.ndarray, depth_scale: float) -> Path:
    """Write a depth map ``(H, W)`` float mm as a 16-bit PNG of ``round(depth_mm / depth_scale)``."""
    path = Path(path)
    return _imwrite(path, depth_to_raw(depth_mm, depth_scale, path))


def write_mask_png(path: Path | str, mask: np.ndarray) -> Path:
    """Write a binary mask ``(H, W)`` (bool or 0/1 or 0/255) as a 0/255 uint8 PNG."""
    path = Path(path)
    m = np.asarray(mask)
    if m.ndim != 2:
        raise DataError(f"{path}: mask must be (H, W), got shape {m.shape}")
    return _imwrite(path, np.where(m > 0, 255, 0).astype(np.uint8))
