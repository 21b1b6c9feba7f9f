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

import os
from pathlib import Path

from bopbench.core.errors import DataError
from bopbench.core.rle import mask_bbox, rle_to_mask
from bopbench.datasets.types import Detection

ORACLE_SEGMENTER = "gt"
ORACLE_DIR = "oracle-detections"


def oracle_detections(ds, cache_dir: Path | str | None = None) -> list[Detection]:
    """The oracle's detections on the BOP19 target images of ``ds`` (scene order, then GT order)."""
    from bopbench.datasets.coco_gt import targets_gt_coco

    reason = ds.no_gt_reason()
    if reason is not None:
        raise DataError(f"segmenter '{ORACLE_SEGMENTER}' (the GT oracle) needs the test GT: {reason}")
    out = []
    for scene_id, gt in sorted(targets_gt_coco(ds, cache_dir).items()):
        for a in gt["annotations"]:
            seg = a["segmentation"]
            out.append(Detection(scene_id=int(scene_id), image_id=int(a["image_id"]), category_id=int(a["category_id"]),
                                 score=1.0, bbox=tuple(mask_bbox(rle_to_mask(seg))), segmentation=seg, time=0.0))
    return out


def oracle_detections_file(ds, cache_dir: Path | str) -> Path:
    """The oracle's default-detections file of ``ds`` under ``cache_dir`` (written on first use)."""
    from bopbench.datasets.coco_gt import gt_digest
    from bopbench.datasets.detections import write_detections

    path = Path(cache_dir) / ORACLE_DIR / f"{ds.layout.detection_prefix(ORACLE_SEGMENTER)}_{gt_digest(ds)}.json"
    if not path.is_file():
        tmp = path.with_name(path.name + f".{os.getpid()}.part")
        write_detections(tmp, oracle_detections(ds, cache_dir))
        os.replace(tmp, path)
    return path
