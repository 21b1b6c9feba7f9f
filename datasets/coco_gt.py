"""Per-scene COCO ground truth of the visible masks (``scene_gt_coco.json``), from whatever the dataset has.

BOP scores segmentations and 2D detections (tasks 5/6) against ``<scene>/scene_gt_coco.json``
(``scene_gt_coco_modal.json`` for modal boxes). :func:`scene_gt_coco` returns that dict:

1. the scene's shipped file, where there is one;
2. else built from ``mask_visib/`` (and ``mask/`` for amodal boxes) as the official toolkit's
   ``scripts/calc_gt_coco.py`` builds it: the target images, per GT instance with at least one
   visible pixel an annotation ``{id, image_id, category_id = obj_id, iscrowd 0, area = visible
   pixels, bbox, segmentation (uncompressed RLE of the visible mask), ignore = visib_fract < 0.1}``,
   the box of the full mask (amodal) or of the visible one (modal); an instance whose full mask is
   empty is left out of the amodal file;
3. else the masks are computed from the GT poses, the models and the depth images, as the toolkit's
   ``calc_gt_masks.py`` does (:mod:`bopbench.datasets.gt_masks`).

Images are ``{id: im_id, width, height}``; categories ``{id: obj_id, name: str(obj_id)}`` for every
object of the dataset. Ids are the scene's (``image_id`` = ``im_id``), as in the toolkit's files.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from bopbench.core.errors import DataError
from bopbench.core.rle import mask_bbox, mask_to_rle
from bopbench.datasets.bop import read_json
from bopbench.datasets.layouts import SCENE_GT_COCO_FILE, SCENE_GT_COCO_MODAL_FILE

BBOX_TYPES = ("amodal", "modal")
# A GT instance less visible than this is an "ignore" annotation (calc_gt_coco.py's visib_fract < 0.1).
IGNORE_BELOW_VISIB_FRACT = 0.1
# Where a scene's GT came from (``gt_source``).
SOURCES = ("shipped", "mask_visib", "rendered")

# (scene_id, im_id) -> [(full mask, visible mask)] of the image's GT instances, each (H, W) bool
MaskSource = Callable[[int, int], list[tuple[np.ndarray, np.ndarray]]]


def gt_coco_file(ds, scene_id: int, bbox_type: str = "amodal") -> Path:
    """``<scene>/scene_gt_coco.json`` (``scene_gt_coco_modal.json`` for modal boxes)."""
    _check_bbox_type(bbox_type)
    name = SCENE_GT_COCO_MODAL_FILE if bbox_type == "modal" else SCENE_GT_COCO_FILE
    return ds.scene_path(scene_id) / name


def _check_bbox_type(bbox_type: str) -> None:
    if bbox_type not in BBOX_TYPES:
        raise DataError(f"bbox type {bbox_type!r}: unknown; expected one of {', '.join(BBOX_TYPES)}")


def gt_source(ds, scene_id: int, bbox_type: str = "amodal") -> str:
    """Which of :data:`SOURCES` :func:`scene_gt_coco` uses for this scene."""
    if gt_coco_file(ds, scene_id, bbox_type).is_file():
        return "shipped"
    if (ds.scene_path(scene_id) / "mask_visib").is_dir():
        return "mask_visib"
    return "rendered"


def image_size(ds) -> tuple[int, int]:
    """``(width, height)`` px of the dataset's test images (camera file, else the layout's)."""
    cam = ds.camera_info
    if cam.get("width") and cam.get("height"):
        return int(cam["width"]), int(cam["height"])
    return tuple(int(v) for v in ds.layout.image_size)


def scene_gt_coco(ds, scene_id: int, bbox_type: str = "amodal", im_ids: list[int] | None = None) -> dict:
    """The COCO GT dict of one scene (see the module docstring for where it comes from).

    Args:
        ds: a :class:`~bopbench.datasets.bop.BopDataset` with GT.
        im_ids: images to annotate when the file is built (default: the scene's BOP19 target images);
            a shipped file is returned as it is.
    """
    src = gt_source(ds, scene_id, bbox_type)
    if src == "shipped":
        return _read_shipped(gt_coco_file(ds, scene_id, bbox_type))
    masks = mask_files(ds) if src == "mask_visib" else _rendered(ds)
    return build_scene_gt_coco(ds, scene_id, target_image_ids(ds, scene_id) if im_ids is None else im_ids,
                               masks, bbox_type)


def target_image_ids(ds, scene_id: int) -> list[int]:
    """Image ids of the scene's BOP19 targets, in the targets file's order (each once)."""
    return list(dict.fromkeys(t.im_id for t in ds.targets_bop19() if t.scene_id == scene_id))


def _read_shipped(path: Path) -> dict:
    data = read_json(path)
    if not isinstance(data, dict) or not all(isinstance(data.get(k), list) for k in ("images", "annotations")):
        raise DataError(f"{path}: expected a COCO object with 'images' and 'annotations' lists")
    data.setdefault("categories", [])
    return data


def _rendered(ds) -> MaskSource:
    from bopbench.datasets.gt_masks import rendered_masks

    return rendered_masks(ds)


def mask_files(ds) -> MaskSource:
    """The dataset's own ``mask/`` and ``mask_visib/`` PNGs as a :data:`MaskSource`."""
    def masks(scene_id: int, im_id: int):
        n = len(ds.gt(scene_id, im_id))
        return [(ds.mask(scene_id, im_id, i), ds.mask_visib(scene_id, im_id, i)) for i in range(n)]
    return masks


def build_scene_gt_coco(ds, scene_id: int, im_ids: list[int], masks: MaskSource, bbox_type: str = "amodal") -> dict:
    """The COCO GT dict of ``im_ids`` of one scene from the instances' masks (calc_gt_coco.py's rules)."""
    _check_bbox_type(bbox_type)
    width, height = image_size(ds)
    images, anns = [], []
    for im_id in im_ids:
        images.append({"id": int(im_id), "width": width, "height": height})
        infos = ds.gt_info(scene_id, im_id)
        for i, (full, visib) in enumerate(masks(scene_id, im_id)):
            ann = _annotation(len(anns) + 1, im_id, ds.gt(scene_id, im_id)[i].obj_id, full, visib,
                              bool(infos[i].visib_fract < IGNORE_BELOW_VISIB_FRACT), bbox_type)
            if ann is not None:
                anns.append(ann)
    cats = [{"id": int(o), "name": str(o), "supercategory": ds.name} for o in ds.obj_ids]
    return {"info": {"description": f"{ds.name}_{ds.split}"}, "licenses": [], "categories": cats,
            "images": images, "annotations": anns}


def _annotation(ann_id: int, im_id: int, obj_id: int, full: np.ndarray, visib: np.ndarray, ignore: bool,
                bbox_type: str) -> dict | None:
    area = int(visib.sum())
    if area < 1:
        return None
    box_of = visib if bbox_type == "modal" else full
    if not box_of.any():
        return None
    return {"id": int(ann_id), "image_id": int(im_id), "category_id": int(obj_id), "iscrowd": 0, "area": area,
            "bbox": mask_bbox(box_of), "segmentation": mask_to_rle(visib),
            "width": int(visib.shape[1]), "height": int(visib.shape[0]), "ignore": ignore}


def write_scene_gt_coco(ds, scene_id: int, im_ids: list[int] | None = None, bbox_type: str = "amodal") -> Path:
    """Write the scene's COCO GT built from its masks (never the shipped file read back) to its place."""
    from bopbench.datasets.writer import write_json

    if im_ids is None:
        im_ids = target_image_ids(ds, scene_id)
    masks = mask_files(ds) if (ds.scene_path(scene_id) / "mask_visib").is_dir() else _rendered(ds)
    return write_json(gt_coco_file(ds, scene_id, bbox_type), build_scene_gt_coco(ds, scene_id, im_ids, masks, bbox_type))


def write_dataset_gt_coco(ds_path: Path, split: str) -> list[Path]:
    """Write every scene's ``scene_gt_coco.json`` of the dataset folder ``ds_path`` (from its masks)."""
    from bopbench.datasets.bop import BopDataset

    ds = BopDataset(Path(ds_path).parent, Path(ds_path).name, split)
    return [write_scene_gt_coco(ds, s) for s in ds.scene_ids]


def gt_digest(ds) -> str:
    """Digest of what the oracle's masks come from: targets, per scene its GT files and camera file,
    its shipped COCO GT or the names and sizes of its mask files."""
    h = hashlib.sha256(ds.targets_file("localization").read_bytes())
    for s in sorted({t.scene_id for t in ds.targets_bop19()}):
        src = gt_source(ds, s)
        h.update(src.encode())
        files = [ds.gt_file(s), ds.gt_info_file(s)]
        files += [gt_coco_file(ds, s)] if src == "shipped" else []
        for p in files:
            h.update(p.read_bytes())
        if src == "mask_visib":
            for p in sorted((ds.scene_path(s) / "mask_visib").iterdir()):
                h.update(f"{p.name}:{p.stat().st_size}".encode())
    return h.hexdigest()[:16]


GT_CACHE_DIR = "gt-coco"


def targets_gt_coco(ds, cache_dir: Path | str | None = None) -> dict[int, dict]:
    """``{scene_id: COCO GT dict}`` of the BOP19 target images of every scene holding a target. With a
    ``cache_dir`` the dicts are kept there (``gt-coco/<dataset>-<split>_<gt_digest>.json``): masks
    computed from the GT poses are rendered once."""
    scenes = sorted({t.scene_id for t in ds.targets_bop19()})
    path = None if cache_dir is None else Path(cache_dir) / GT_CACHE_DIR / f"{ds.name}-{ds.split}_{gt_digest(ds)}.json"
    if path is not None and path.is_file():
        return {int(k): v for k, v in read_json(path).items()}
    out = {s: scene_gt_coco(ds, s, im_ids=target_image_ids(ds, s)) for s in scenes}
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.part")
        tmp.write_text(json.dumps({str(k): v for k, v in out.items()}), encoding="utf-8")
        os.replace(tmp, path)
    return out
