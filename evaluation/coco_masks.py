"""The masks of a run, scored as the BOP22 segmentation task scores them: ``segAP`` (mask AP) and
``boxAP`` (box AP, amodal GT boxes), per object, with bootstrap intervals over the images.

The detections scored are a segmentation ensemble's candidate masks as ingested (the top masks of
each segmenter per image and object, their union for an ensemble), against the COCO GT of the
run's images (:func:`bopbench.datasets.coco_gt.scene_gt_coco`), with
:mod:`bopbench.evaluation.coco_eval`'s COCOeval (the toolkit's). Per object: the AP of COCOeval's
accumulated precision for that category alone (IoU 0.50:0.95, all areas, 100 detections), -1 where
the object has no GT. Intervals: the images resampled with replacement as for AR
(:func:`bopbench.evaluation.bootstrap.resample_weights`); each resample re-accumulates COCOeval's
per-image results (no re-matching), its AP the same mean.
"""
from __future__ import annotations

import copy

import numpy as np

from bopbench.core.quiet import quiet_stdout

from .bootstrap import percentile_interval, resample_weights
from .coco_eval import accumulated_cocoeval, merged_inputs, np1_mean

SEG_BOOTSTRAP = 200
"""Resamples of the mask AP intervals (each re-accumulates COCOeval's per-image results)."""


def candidate_results(cands_by_image: dict[tuple[int, int], tuple]) -> list[dict]:
    """COCO results (the default-detections entries) of ingested candidates, per image in order."""
    out = []
    for (scene_id, im_id), cands in cands_by_image.items():
        out += [{"scene_id": int(scene_id), "image_id": int(im_id), "category_id": int(c.obj_id),
                 "score": float(c.score), "bbox": [float(v) for v in c.bbox], "segmentation": c.mask_rle}
                for c in cands]
    return out


def _ap(precision: np.ndarray, k: int | None = None) -> float:
    """AP at IoU 0.50:0.95, all areas, 100 detections (COCOeval's first stat), of all or one category."""
    p = precision[:, :, :, 0, -1] if k is None else precision[:, :, k, 0, -1]
    p = p[p > -1]
    return float(np1_mean(p)) if p.size else -1.0


def _resampled_ap(ev, weights: np.ndarray) -> float:
    """AP of one resample: COCOeval's per-image results re-accumulated with image i drawn w_i times
    (only for the first area range, all, and the largest number of detections, 100: the AP's)."""
    pe = ev._paramsEval
    n_img, n_a = len(pe.imgIds), len(pe.areaRng)
    pos = np.repeat(np.arange(n_img), weights)
    r = copy.copy(ev)
    r.params = r._paramsEval = copy.copy(pe)
    r.params.imgIds = list(range(len(pos)))
    r.params.areaRng, r.params.areaRngLbl, r.params.maxDets = pe.areaRng[:1], pe.areaRngLbl[:1], pe.maxDets[-1:]
    r.evalImgs = [ev.evalImgs[k * n_a * n_img + i] for k in range(len(pe.catIds)) for i in pos]
    with quiet_stdout():
        r.accumulate()
    return _ap(r.eval["precision"])


def _scores(gt: dict, results: list[dict], ann_type: str, n_boot: int, seed: int, level: float) -> dict:
    ev = accumulated_cocoeval(gt, [dict(r) for r in results], ann_type)
    prec = ev.eval["precision"]
    out = {"AP": _ap(prec), "per_object": {int(c): _ap(prec, k) for k, c in enumerate(ev._paramsEval.catIds)}}
    if n_boot:
        W = resample_weights(len(ev._paramsEval.imgIds), n_boot, seed)
        draws = np.array([_resampled_ap(ev, w) for w in W])
        out["AP_ci_low"], out["AP_ci_high"] = percentile_interval(draws, level)
    return out


def mask_scores(gt_by_scene: dict[int, dict], images: list[tuple[int, int]], results: list[dict],
                n_boot: int = SEG_BOOTSTRAP, seed: int = 0, level: float = 0.95) -> dict:
    """``{"segAP", "segAP_ci_low", "segAP_ci_high", "boxAP", "per_object": {obj_id: {"segAP", "boxAP"}},
    "n_masks"}`` of ``results`` (``n_masks``: those on ``images``) (COCO results, e.g. :func:`candidate_results`) on ``images``.

    ``gt_by_scene``: the scenes' COCO GT (:func:`bopbench.datasets.coco_gt.targets_gt_coco`), holding
    at least ``images``; ``n_boot`` 0: no interval."""
    org: dict[int, dict[int, None]] = {}
    for s, im in sorted(images):
        org.setdefault(int(s), {})[int(im)] = None
    gt_scenes = [(s, gt_by_scene[s]) for s in org]
    seg = _scores(*merged_inputs(gt_scenes, org, results, "segm"), "segm", n_boot, seed, level)
    box = _scores(*merged_inputs(gt_scenes, org, results, "bbox"), "bbox", 0, seed, level)
    on = {(int(s), int(im)) for s, im in images}
    n_masks = sum((r["scene_id"], r["image_id"]) in on for r in results)
    out = {"segAP": seg["AP"], "boxAP": box["AP"], "n_masks": n_masks,
           "per_object": {o: {"segAP": seg["per_object"][o], "boxAP": box["per_object"][o]} for o in seg["per_object"]}}
    if "AP_ci_low" in seg:
        out["segAP_ci_low"], out["segAP_ci_high"] = seg["AP_ci_low"], seg["AP_ci_high"]
    return out
