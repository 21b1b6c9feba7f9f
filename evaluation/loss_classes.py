"""Where a segmentation ensemble loses its BOP19 targets: each target falls in exactly one class.

- ``correct``: matched by the evaluator's own per-target matching at MSSD < :data:`CORRECT_MSSD_TH`
  x diameter (the counts of :class:`~bopbench.evaluation.image_matches.Bop19Matches`);
- ``no_mask``: no candidate mask of its object (as ingested) has IoU >= :data:`GOOD_MASK_IOU` with its
  visible GT mask;
- ``wrong_pose``: a good mask, but no correct pose (not yet split into coarse pose / hypothesis
  selection / refinement / NMS).

The targets of an image and object are the evaluator's (its ``inst_count`` most visible GT instances).
The evaluator counts correct targets per image and object, not per instance: within one image and
object the correct ones are credited first to targets with a good mask, so
``no_mask = min(targets - good, targets - correct)`` and ``wrong_pose`` is the rest.
The *mask ceiling* is the AR reachable if every target with a good mask were posed right:
``(targets - no_mask) / targets``.
"""
from __future__ import annotations

import numpy as np

from bopbench.core.errors import DataError

from .gt_matching import valid_gts_bop19

CORRECT_MSSD_TH = 0.2
"""A target counts as correct when matched at MSSD < 0.2 x its object's diameter."""
GOOD_MASK_IOU = 0.5
CLASSES = ("correct", "wrong_pose", "no_mask")


def _rles(segs: list[dict], h: int, w: int) -> list:
    from pycocotools import mask as mask_utils

    return [mask_utils.frPyObjects(s, h, w) if isinstance(s["counts"], list) else s for s in segs]


def _instance_masks(ds, scene_id: int, im_id: int, anns: list[dict]) -> dict[int, dict]:
    """``{GT index: visible-mask RLE}``: the image's annotations are its instances with visible pixels,
    in GT order (as calc_gt_coco.py writes them)."""
    visible = [i for i, info in enumerate(ds.gt_info(scene_id, im_id)) if info.px_count_visib > 0]
    if len(visible) != len(anns):
        raise DataError(f"scene {scene_id} image {im_id}: {len(anns)} COCO GT annotations but {len(visible)} "
                        f"instances with visible pixels in scene_gt_info.json: cannot tell which mask is whose")
    return {i: a["segmentation"] for i, a in zip(visible, anns)}


def good_mask_counts(ds, gt_by_scene: dict[int, dict], cands_by_image: dict, targets) -> dict[tuple, int]:
    """``{(scene_id, im_id, obj_id): targets with a good mask}`` over the images of ``cands_by_image``.

    ``cands_by_image``: ``{(scene_id, im_id): candidates}`` (each with ``obj_id`` and ``mask_rle``).
    """
    from pycocotools import mask as mask_utils

    want: dict[tuple[int, int], dict[int, int]] = {}
    for t in targets:
        want.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    out: dict[tuple, int] = {}
    for (s, im), cands in cands_by_image.items():
        anns = [a for a in gt_by_scene[s]["annotations"] if a["image_id"] == im]
        masks = _instance_masks(ds, s, im, anns)
        gts, infos = ds.gt(s, im), ds.gt_info(s, im)
        valid = valid_gts_bop19(np.array([g.obj_id for g in gts]), np.array([i.visib_fract for i in infos]),
                                want.get((s, im), {}))
        for g in np.flatnonzero(valid):
            obj = int(gts[g].obj_id)
            mine = [c.mask_rle for c in cands if c.obj_id == obj]
            key = (s, im, obj)
            out[key] = out.get(key, 0)
            if g in masks and mine:
                h, w = masks[g]["size"]
                iou = mask_utils.iou(_rles(mine, h, w), _rles([masks[g]], h, w), [0])
                out[key] += int(np.max(iou) >= GOOD_MASK_IOU)
    return out


def _classes(n: int, correct: int, good: int) -> dict[str, int]:
    no_mask = min(n - good, n - correct)
    return {"correct": correct, "wrong_pose": n - correct - no_mask, "no_mask": no_mask}


def loss_classes(matches, good: dict[tuple, int], mssd_ths=None) -> dict:
    """Counts and shares of :data:`CLASSES` over the targets, per object too, and the mask ceiling.

    Args:
        matches: the ensemble's :class:`~bopbench.evaluation.image_matches.Bop19Matches` (with MSSD).
        good: :func:`good_mask_counts`.
        mssd_ths: the evaluator's MSSD thresholds (default: the BOP19 ones, 0.05 ... 0.50).
    """
    if "mssd" not in matches.tp:
        raise DataError("loss classes: the evaluation has no MSSD (evaluate with mssd among --metrics)")
    ths = np.asarray(mssd_ths if mssd_ths is not None else np.arange(1, 11) * 0.05)
    col = int(np.flatnonzero(np.isclose(ths, CORRECT_MSSD_TH))[0])
    total = dict.fromkeys(CLASSES, 0)
    per_obj = {int(o): dict.fromkeys(CLASSES, 0) for o in matches.obj_ids}
    for i, (s, im) in enumerate(matches.image_keys):
        for j, o in enumerate(matches.obj_ids):
            n = int(matches.n_targets[i, j])
            if n:
                c = _classes(n, int(matches.tp["mssd"][i, j, col]), min(good.get((int(s), int(im), int(o)), 0), n))
                for k in CLASSES:
                    total[k] += c[k]
                    per_obj[int(o)][k] += c[k]
    n = sum(total.values())
    return {"mssd_threshold": CORRECT_MSSD_TH, "good_mask_iou": GOOD_MASK_IOU, "n_targets": n, "counts": total,
            "shares": {k: (v / n if n else 0.0) for k, v in total.items()},
            "mask_ceiling": (n - total["no_mask"]) / n if n else 0.0,
            "per_object": {o: c for o, c in per_obj.items() if sum(c.values())}}
