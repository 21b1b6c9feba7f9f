"""Where a segmentation ensemble loses its BOP19 targets: each target (one GT instance) in exactly one class.

A target is posed right when its MSSD is below :data:`CORRECT_MSSD_TH` x its object's diameter. A mask
is *good* for a target when its IoU with the target's visible GT mask is >= :data:`GOOD_MASK_IOU`. The
first rule that applies gives the class:

1. ``correct``: the evaluator's own matching (its estimates per object, the ``inst_count`` of highest
   score, visited by decreasing score; each takes the unmatched valid GT instance of smallest error below
   the threshold) matches the target at that threshold;
2. ``no_mask``: no candidate mask of its object (as ingested) is good for it;
3. ``nms``: the refined pose of one of its good masks is right, but no final pose matched it (NMS kept
   another pose of the object, or the evaluator gave that pose to another instance);
4. ``refinement``: the coarse hypothesis that refinement refined, of one of its good masks, was right,
   and no refined pose of a good mask is;
5. ``selection``: a coarse hypothesis of a good mask was right, but refinement picked (by its screened
   ``S_final``) another, wrong one (the refined poses of the hypotheses not picked are not kept);
6. ``coarse``: no coarse hypothesis and no refined pose of any good mask is right (a good mask whose
   candidate was skipped, e.g. for want of depth, has none).

``nms``, ``refinement``, ``selection`` and ``coarse`` make up *wrong pose from a good mask*
(``wrong_pose``). The *mask ceiling* is the AR reachable if every target with a good mask were posed
right: ``(targets - no_mask) / targets``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bopbench.core.errors import DataError

from .estimates import top_by_score
from .gt_matching import greedy_match, gt_visit_order, valid_gts_bop19
from .pose_error import mssd_batch

CORRECT_MSSD_TH = 0.2
"""A pose is right for a target when its MSSD < 0.2 x the object's diameter (every stage, same threshold)."""
GOOD_MASK_IOU = 0.5
WRONG_POSE = ("nms", "selection", "refinement", "coarse")
CLASSES = ("correct",) + WRONG_POSE + ("no_mask",)
TARGET_FIELDS = ("scene_id", "im_id", "obj_id", "gt_id", "class", "pose_from")
"""A target's row; ``pose_from``: the segmenter of the final pose that matched it, else of the final pose of
its object nearest to it (by MSSD), "" when its object has no final pose."""


@dataclass(frozen=True)
class CandidateRecord:
    """What the stages recorded of one candidate mask.

    ``hyp_R`` (H, 3, 3) / ``hyp_t`` (H, 3) mm: its coarse hypotheses (H = 0: the candidate was skipped
    or its coarse pose is invalid); ``hyp_index``: the one refinement refined; ``refined_R`` /
    ``refined_t``: its refined pose (None when there is no valid one).
    """

    obj_id: int
    segmenter: str
    det_index: int
    mask_rle: dict
    hyp_R: np.ndarray
    hyp_t: np.ndarray
    hyp_index: int = 0
    refined_R: np.ndarray | None = None
    refined_t: np.ndarray | None = None


@dataclass(frozen=True)
class FinalPose:
    """One row of the results CSV: object, score, pose, and the segmenter whose mask produced it."""

    obj_id: int
    score: float
    R: np.ndarray
    t: np.ndarray
    segmenter: str = ""


@dataclass(frozen=True)
class ImageRecords:
    """One target image: its GT (``gt_obj`` (G,), ``gt_R`` (G, 3, 3), ``gt_t`` (G, 3)), the targets among
    it (``valid`` (G,) bool), the visible GT masks (``{GT index: RLE}``), its final poses and candidates."""

    scene_id: int
    im_id: int
    gt_obj: np.ndarray
    gt_R: np.ndarray
    gt_t: np.ndarray
    valid: np.ndarray
    masks: dict
    finals: tuple
    candidates: tuple
    inst_count: dict


def _rles(segs: list[dict], h: int, w: int) -> list:
    from pycocotools import mask as mask_utils

    return [mask_utils.frPyObjects(s, h, w) if isinstance(s["counts"], list) else s for s in segs]


def instance_masks(ds, scene_id: int, im_id: int, anns: list[dict]) -> dict[int, dict]:
    """``{GT index: visible-mask RLE}``: the image's COCO GT annotations are its instances with visible
    pixels, in GT order (as calc_gt_coco.py writes them)."""
    visible = [i for i, info in enumerate(ds.gt_info(scene_id, im_id)) if info.px_count_visib > 0]
    if len(visible) != len(anns):
        raise DataError(f"scene {scene_id} image {im_id}: {len(anns)} COCO GT annotations but {len(visible)} "
                        f"instances with visible pixels in scene_gt_info.json: cannot tell which mask is whose")
    return {i: a["segmentation"] for i, a in zip(visible, anns)}


def image_records(ds, gt_by_scene: dict, key: tuple, inst_count: dict, finals, candidates) -> ImageRecords:
    """The :class:`ImageRecords` of image ``key`` = (scene_id, im_id) of ``ds`` (a BopDataset with GT);
    ``gt_by_scene``: the scenes' COCO GT (:func:`bopbench.datasets.coco_gt.targets_gt_coco`)."""
    s, im = key
    anns = [a for a in gt_by_scene[s]["annotations"] if a["image_id"] == im]
    gts, infos = ds.gt(s, im), ds.gt_info(s, im)
    gt_obj = np.array([g.obj_id for g in gts], np.int64)
    valid = valid_gts_bop19(gt_obj, np.array([i.visib_fract for i in infos]), inst_count)
    return ImageRecords(int(s), int(im), gt_obj, np.array([g.R for g in gts], float).reshape(-1, 3, 3),
                        np.array([g.t for g in gts], float).reshape(-1, 3), valid, instance_masks(ds, s, im, anns),
                        tuple(finals), tuple(candidates), dict(inst_count))


def _right(R, t, img: ImageRecords, g: int, model) -> np.ndarray:
    """(E,) bool: the poses (E, 3, 3) / (E, 3) are right for GT ``g`` (MSSD < threshold x diameter)."""
    R, t = np.asarray(R, float).reshape(-1, 3, 3), np.asarray(t, float).reshape(-1, 3)
    if not len(R):
        return np.zeros(0, bool)
    err = mssd_batch(R, t, img.gt_R[g], img.gt_t[g], model.points, model.syms) / model.diameter
    return err < CORRECT_MSSD_TH


def evaluator_matches(img: ImageRecords, models: dict) -> tuple[dict[int, int], list[bool]]:
    """``({matched GT index: final pose row}, per final pose: it matched a target)`` by the evaluator's
    rules at the threshold."""
    order = gt_visit_order(len(img.gt_obj))
    matched, correct = {}, [False] * len(img.finals)
    for o, n in img.inst_count.items():
        rows = top_by_score([i for i, f in enumerate(img.finals) if f.obj_id == o],
                            np.array([f.score for f in img.finals]), n)
        g_idx = order[img.gt_obj[order] == o]
        if not rows or not len(g_idx):
            continue
        err = np.stack([_errors(img.finals[r], img, g_idx, models[o]) for r in rows])  # (E_o, G_o)
        hit = greedy_match(err[:, :, None], np.array([CORRECT_MSSD_TH]), img.valid[g_idx])[0]
        for r, h in zip(rows, hit):
            if h >= 0:
                matched[int(g_idx[h])] = r
                correct[r] = True
    return matched, correct


def pose_from(img: ImageRecords, g: int, matched: dict[int, int], model) -> str:
    """The segmenter of the final pose that matched GT ``g``, else of its object's final pose nearest to it."""
    if g in matched:
        return img.finals[matched[g]].segmenter
    mine = [f for f in img.finals if f.obj_id == img.gt_obj[g]]
    if not mine:
        return ""
    err = [float(_errors(f, img, np.array([g]), model)[0]) for f in mine]
    return mine[int(np.argmin(err))].segmenter


def _errors(f: FinalPose, img: ImageRecords, g_idx: np.ndarray, model) -> np.ndarray:
    """(G_o,) MSSD / diameter of one final pose against the GT instances ``g_idx``."""
    R = np.repeat(np.asarray(f.R, float).reshape(1, 3, 3), len(g_idx), 0)
    t = np.repeat(np.asarray(f.t, float).reshape(1, 3), len(g_idx), 0)
    return mssd_batch(R, t, img.gt_R[g_idx], img.gt_t[g_idx], model.points, model.syms) / model.diameter


def _good_masks(img: ImageRecords, g: int) -> list[CandidateRecord]:
    """The candidates of GT ``g``'s object whose mask has IoU >= :data:`GOOD_MASK_IOU` with its visible mask."""
    from pycocotools import mask as mask_utils

    mine = [c for c in img.candidates if c.obj_id == img.gt_obj[g]]
    if g not in img.masks or not mine:
        return []
    h, w = img.masks[g]["size"]
    iou = np.asarray(mask_utils.iou(_rles([c.mask_rle for c in mine], h, w), _rles([img.masks[g]], h, w), [0]))
    return [c for c, v in zip(mine, iou.reshape(-1)) if v >= GOOD_MASK_IOU]


def target_class(img: ImageRecords, g: int, matched, model) -> str:
    """The class of target ``g`` of ``img`` (the module doc's rules, in order)."""
    if g in matched:
        return "correct"
    good = _good_masks(img, g)
    if not good:
        return "no_mask"
    refined = [c for c in good if c.refined_R is not None]
    if refined and _right([c.refined_R for c in refined], [c.refined_t for c in refined], img, g, model).any():
        return "nms"
    hyps = [c for c in good if 0 <= c.hyp_index < len(c.hyp_R)]
    if hyps and _right([c.hyp_R[c.hyp_index] for c in hyps], [c.hyp_t[c.hyp_index] for c in hyps], img, g,
                       model).any():
        return "refinement"
    if any(_right(c.hyp_R, c.hyp_t, img, g, model).any() for c in good):
        return "selection"
    return "coarse"


def classify_image(img: ImageRecords, models: dict) -> tuple[list[tuple], list[bool]]:
    """``(target rows (:data:`TARGET_FIELDS`), per final pose: correct)`` of one image."""
    matched, correct = evaluator_matches(img, models)
    rows = []
    for g in (int(g) for g in np.flatnonzero(img.valid)):
        model = models[int(img.gt_obj[g])]
        rows.append((img.scene_id, img.im_id, int(img.gt_obj[g]), g, target_class(img, g, matched, model),
                     pose_from(img, g, matched, model)))
    return rows, correct


def summarize(rows: list[tuple]) -> dict:
    """Counts and shares of :data:`CLASSES` over the target rows, per object too, and the mask ceiling."""
    total = dict.fromkeys(CLASSES, 0)
    per_obj: dict[int, dict] = {}
    for _, _, o, _, c, *_ in rows:
        total[c] += 1
        per_obj.setdefault(int(o), dict.fromkeys(CLASSES, 0))[c] += 1
    n = len(rows)
    shares = {k: (v / n if n else 0.0) for k, v in total.items()}
    return {"mssd_threshold": CORRECT_MSSD_TH, "good_mask_iou": GOOD_MASK_IOU, "n_targets": n, "counts": total,
            "shares": shares, "wrong_pose": sum(total[k] for k in WRONG_POSE),
            "mask_ceiling": (n - total["no_mask"]) / n if n else 0.0,
            "per_object": {o: per_obj[o] for o in sorted(per_obj)},
            "per_object_shares": {o: {k: v / sum(per_obj[o].values()) for k, v in per_obj[o].items()}
                                  for o in sorted(per_obj)},
            "targets": {"fields": list(TARGET_FIELDS), "rows": [list(r) for r in rows]}}


def pose_sources(finals: list[FinalPose], correct: list[bool], ensemble) -> dict:
    """Per segmenter of ``ensemble``: its final poses and correct ones (counts, and shares of all)."""
    n, n_ok = len(finals), sum(correct)
    out = {}
    for s in ensemble:
        k = sum(f.segmenter == s for f in finals)
        k_ok = sum(f.segmenter == s and c for f, c in zip(finals, correct))
        out[s] = {"poses": k, "correct": k_ok, "pose_share": k / n if n else 0.0,
                  "correct_share": k_ok / n_ok if n_ok else 0.0}
    return out


def loss_classes(images: list[ImageRecords], models: dict, ensemble=()) -> dict:
    """The ``"loss_classes"`` entry of an ensemble's evaluation over its target images, with
    ``pose_sources`` (:func:`pose_sources`); ``models``: ``{obj_id: ObjectModel}`` of the evaluator."""
    rows, finals, correct = [], [], []
    for img in images:
        r, c = classify_image(img, models)
        rows += r
        finals += img.finals
        correct += c
    out = summarize(rows)
    out["pose_sources"] = pose_sources(finals, correct, ensemble)
    return out


def target_classes(loss: dict) -> dict[tuple, tuple[str, str]]:
    """``{(scene_id, im_id, obj_id, gt_id): (class, pose_from)}`` from a ``"loss_classes"`` entry."""
    f = loss["targets"]["fields"]
    i = [f.index(k) for k in TARGET_FIELDS]
    return {tuple(int(r[j]) for j in i[:4]): (r[i[4]], r[i[5]]) for r in loss["targets"]["rows"]}


def ensemble_gain(base: dict, more: dict, added: str = "") -> dict:
    """What adding segmenter ``added`` gained: ``base`` and ``more`` are the ``"loss_classes"`` entries of
    two ensembles that differ by it. ``newly_correct``: targets correct with it, not without;
    ``lost``: correct without it, not with it (the base's candidates and poses are all still there: NMS
    kept another, worse pose), ``lost_to_added`` of them where that pose is the added segmenter's."""
    a, b = target_classes(base), target_classes(more)
    common = a.keys() & b.keys()
    new = sum(a[k][0] != "correct" and b[k][0] == "correct" for k in common)
    lost = [k for k in common if a[k][0] == "correct" and b[k][0] != "correct"]
    return {"newly_correct": new, "lost": len(lost), "lost_to_added": sum(b[k][1] == added for k in lost) if added else 0,
            "net": new - len(lost), "n_targets": len(common)}


def loss_table(loss: dict) -> str:
    """Plain-text table of the classes per object (rows) and in all."""
    head = f"{'obj':>5s} {'n':>4s} " + " ".join(f"{c:>10s}" for c in CLASSES)
    lines = [head]
    for o, c in list(loss["per_object"].items()) + [("all", loss["counts"])]:
        lines.append(f"{o!s:>5s} {sum(c.values()):4d} " + " ".join(f"{c.get(k, 0):10d}" for k in CLASSES))
    return "\n".join(lines)
