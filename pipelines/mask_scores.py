"""Every run scores its masks: each ensemble's candidate masks as ingested (and, for a union, each
segmenter's share of them), as the BOP22 segmentation task scores masks (:mod:`bopbench.evaluation.coco_masks`).

Into the ensemble's ``evaluation.json`` (key ``"segmentation"``) and its tracked metrics: ``segAP``
(with ``segAP_ci_low`` / ``_ci_high`` where the run draws intervals), ``boxAP``, ``segAP_obj_<id>``,
and for a union ``segAP_<segmenter>``; and where each ensemble loses its targets
(:mod:`bopbench.evaluation.loss_classes`: key ``"loss_classes"``, metrics ``loss_share_<class>``,
``loss_n_<class>``, ``mask_ceiling``).
"""
from __future__ import annotations

import json


def segmentation_metrics(seg: dict) -> dict[str, float]:
    """The tracked metrics of an evaluation's ``"segmentation"`` entry."""
    out = {k: float(seg[k]) for k in ("segAP", "segAP_ci_low", "segAP_ci_high", "boxAP") if seg.get(k) is not None}
    out.update({f"segAP_obj_{o}": float(v["segAP"]) for o, v in seg.get("per_object", {}).items()})
    out.update({f"segAP_{s}": float(v["segAP"]) for s, v in seg.get("per_segmenter", {}).items()})
    return out


def ensemble_mask_scores(ensemble: tuple[str, ...], cands_by_image: dict, gt_by_scene: dict, n_boot: int,
                         seed: int) -> dict:
    """The ``"segmentation"`` entry of one ensemble: its union's scores, and per segmenter of a union."""
    from bopbench.evaluation.coco_masks import candidate_results, mask_scores

    images = list(cands_by_image)
    seg = mask_scores(gt_by_scene, images, candidate_results(cands_by_image), n_boot=n_boot, seed=seed)
    if len(ensemble) > 1:
        seg["per_segmenter"] = {
            s: mask_scores(gt_by_scene, images, candidate_results(
                {im: tuple(c for c in cs if c.segmenter == s) for im, cs in cands_by_image.items()}), n_boot=0)
            for s in ensemble}
    return seg


def loss_metrics(loss: dict) -> dict[str, float]:
    """The tracked metrics of an evaluation's ``"loss_classes"`` entry: shares and counts of the classes
    (``wrong_pose`` = the sum of its four), the mask ceiling, and per segmenter its share of the final
    poses that are correct (``correct_share_<segmenter>``, ``correct_n_<segmenter>``)."""
    out = {f"loss_share_{k}": float(v) for k, v in loss["shares"].items()}
    out.update({f"loss_n_{k}": float(v) for k, v in loss["counts"].items()})
    n = loss["n_targets"]
    out.update(loss_n_wrong_pose=float(loss["wrong_pose"]), loss_share_wrong_pose=loss["wrong_pose"] / n if n else 0.0)
    out["mask_ceiling"] = float(loss["mask_ceiling"])
    for s, v in loss.get("pose_sources", {}).items():
        out.update({f"correct_share_{s}": float(v["correct_share"]), f"correct_n_{s}": float(v["correct"])})
    return out


def _loss_classes(ds, res, cands_by_image: dict, gt_by_scene: dict, cache, stages) -> dict | None:
    """The ensemble's loss classes (BOP19 localization with MSSD only), None otherwise; the evaluator's
    own count of correct targets at the threshold is kept beside them (``correct_evaluator``)."""
    import numpy as np

    from bopbench.evaluation.image_matches import Bop19Matches, load_matches
    from bopbench.evaluation.loss_classes import CORRECT_MSSD_TH
    from bopbench.pipelines.run import MATCHES_FILE
    from bopbench.pipelines.stage_records import ensemble_loss_classes

    path = res.out_dir / MATCHES_FILE
    matches = load_matches(path) if path.is_file() else None
    if not isinstance(matches, Bop19Matches) or "mssd" not in matches.tp or cache is None:
        return None
    loss = ensemble_loss_classes(ds, res, cache, stages, cands_by_image, gt_by_scene, matches.image_keys)
    col = int(np.flatnonzero(np.isclose(np.arange(1, 11) * 0.05, CORRECT_MSSD_TH))[0])
    loss["correct_evaluator"] = int(matches.tp["mssd"][:, :, col].sum())
    return loss


def score_masks_into(ds, res, cands_by_image: dict, gt_by_scene: dict, n_boot: int, seed: int, cache=None,
                     stages=None) -> None:
    """Add the mask scores and the loss classes to an evaluated
    :class:`~bopbench.pipelines.run.EnsembleResult` (its evaluation.json rewritten, its metrics
    updated); a failure is recorded in ``res.errors``. ``cache`` and ``stages`` (the run's cache and
    stage registry) give the stages' records the loss classes read; without them there are none."""
    from bopbench.core.digest import json_safe

    try:
        seg = json_safe(ensemble_mask_scores(res.ensemble, cands_by_image, gt_by_scene, n_boot, seed))
        loss = json_safe(_loss_classes(ds, res, cands_by_image, gt_by_scene, cache, stages))
    except Exception as exc:  # the poses' evaluation is on disk: report, do not lose it
        res.errors.append(f"mask scoring failed: {type(exc).__name__}: {exc}")
        return
    res.evaluation["segmentation"] = seg
    res.metrics.update(segmentation_metrics(seg))
    if loss is not None:
        res.evaluation["loss_classes"] = loss
        res.metrics.update(loss_metrics(loss))
    (res.out_dir / "evaluation.json").write_text(json.dumps(res.evaluation, indent=2))
