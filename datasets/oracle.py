"""The oracle segmenter ``gt``: one detection per GT instance, from its visible GT mask.

``--segmentation gt`` (alone, or in an ensemble such as ``sam,gt``) needs no detections file: its
detections are the annotations of the scenes' COCO GT (:func:`bopbench.datasets.coco_gt.scene_gt_coco`:
the shipped ``scene_gt_coco.json``, else ``mask_visib/``, else the masks computed from the GT poses)
of the target images: category = obj_id, score 1, time 0 (an oracle takes no time), bbox = the
visible mask's box, segmentation = the visible mask. The name is reserved: a segmenter's own
detections file called ``gt_...`` is used only when named with ``--detections gt=PATH``.

The detections are written once as a default-detections file into the cache folder, named by a
digest of the GT files they come from, so that the pipeline ingests them like any other file (and its
content-addressed keys follow the GT).
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path

from bopbench.core.errors import DataError
from bopbench.core.rle import mask_bbox, rle_to_mask
from bopbench.datasets.types import Detection

ORACLE_SEGMENTER = "gt"
ORACLE_DIR = "oracle-detections"


def oracle_detections(ds) -> list[Detection]:
    """The oracle's detections on the BOP19 target images of ``ds`` (scene order, then GT order)."""
    from bopbench.datasets.coco_gt import scene_gt_coco, target_image_ids

    reason = ds.no_gt_reason()
    if reason is not None:
        raise DataError(f"segmenter '{ORACLE_SEGMENTER}' (the GT oracle) needs the test GT: {reason}")
    out = []
    for scene_id in sorted({t.scene_id for t in ds.targets_bop19()}):
        gt = scene_gt_coco(ds, scene_id, im_ids=target_image_ids(ds, scene_id))
        for a in gt["annotations"]:
            seg = a["segmentation"]
            out.append(Detection(scene_id=int(scene_id), image_id=int(a["image_id"]), category_id=int(a["category_id"]),
                                 score=1.0, bbox=tuple(mask_bbox(rle_to_mask(seg))), segmentation=seg, time=0.0))
    return out


def _gt_digest(ds) -> str:
    """Digest of what the oracle's masks come from: targets, per scene its GT files and camera file,
    its shipped COCO GT or the names and sizes of its mask files."""
    from bopbench.datasets.coco_gt import gt_coco_file, gt_source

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


def oracle_detections_file(ds, cache_dir: Path | str) -> Path:
    """The oracle's default-detections file of ``ds`` under ``cache_dir`` (written on first use)."""
    from bopbench.datasets.detections import write_detections

    path = Path(cache_dir) / ORACLE_DIR / f"{ds.layout.detection_prefix(ORACLE_SEGMENTER)}_{_gt_digest(ds)}.json"
    if not path.is_file():
        tmp = path.with_name(path.name + f".{os.getpid()}.part")
        write_detections(tmp, oracle_detections(ds))
        os.replace(tmp, path)
    return path
