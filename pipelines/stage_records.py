"""The stages' cached records of one ensemble, as the plain records the loss classes read
(:mod:`bopbench.evaluation.loss_classes`): per candidate its coarse hypotheses and refined pose, per image
its final poses (the results CSV's rows) with the segmenter each came from (the provenance sidecar).

Everything is read back from the content-addressed cache through the stages' declared result types
(``registry.spec(stage).result``), so the records are the same on every scheduler and on a rerun from cache.
"""
from __future__ import annotations

import json

import numpy as np


def _coarse(cache, stages, ck) -> tuple[np.ndarray, np.ndarray]:
    """``(hyp_R (H, 3, 3), hyp_t (H, 3))`` of a candidate's coarse pose; H = 0 when skipped or invalid."""
    none = np.zeros((0, 3, 3)), np.zeros((0, 3))
    k = ck.key("matching")
    if not cache.has(k):
        return none
    try:
        c = stages.spec("matching").result.from_arrays(cache.arrays(k))
    except (KeyError, ValueError, IndexError):  # a skipped candidate has no coarse pose
        return none
    if not getattr(c, "valid", True):
        return none
    hR = np.asarray(getattr(c, "hyp_R", np.zeros((0, 3, 3))), float).reshape(-1, 3, 3)
    if len(hR):
        return hR, np.asarray(c.hyp_t, float).reshape(-1, 3)
    return np.asarray(c.R, float).reshape(1, 3, 3), np.asarray(c.t, float).reshape(1, 3)


def _refined(cache, stages, ck):
    """``(R, t, hyp_index)`` of a candidate's valid refined pose, or ``(None, None, -1)``."""
    k = ck.key("refinement")
    if not cache.has(k):
        return None, None, -1
    try:
        r = stages.spec("refinement").result.from_arrays(cache.arrays(k))
        R, t = np.asarray(r.R, float), np.asarray(r.t, float)
    except (KeyError, ValueError, IndexError):
        return None, None, -1
    if not getattr(r, "valid", True):
        return None, None, int(getattr(r, "hyp_index", 0))
    return R.reshape(3, 3), t.reshape(3), int(getattr(r, "hyp_index", 0))


def candidate_records(cache, stages, ik, cands: tuple) -> list:
    """The :class:`~bopbench.evaluation.loss_classes.CandidateRecord` of one image's candidates."""
    from bopbench.evaluation.loss_classes import CandidateRecord

    out = []
    for c, ck in zip(cands, ik.cands if ik is not None and not isinstance(ik, str) else [None] * len(cands)):
        hR, ht = _coarse(cache, stages, ck) if ck is not None else (np.zeros((0, 3, 3)), np.zeros((0, 3)))
        R, t, hyp = _refined(cache, stages, ck) if ck is not None else (None, None, -1)
        out.append(CandidateRecord(int(c.obj_id), str(c.segmenter), int(c.det_index), c.mask_rle, hR, ht,
                                   hyp if hyp >= 0 else 0, R, t))
    return out


def final_poses_by_image(res) -> dict[tuple, list]:
    """``{(scene_id, im_id): [FinalPose]}`` from the ensemble's results CSV and its provenance sidecar."""
    from bopbench.datasets.results import read_results_csv
    from bopbench.evaluation.loss_classes import FinalPose
    from bopbench.pipelines.provenance import provenance_path

    est = read_results_csv(res.csv_path)
    side = provenance_path(res.csv_path)
    segs = [e["segmenter"] for e in json.loads(side.read_text())] if side.is_file() else [""] * len(est)
    out: dict[tuple, list] = {}
    for e, s in zip(est, segs):
        out.setdefault((int(e.scene_id), int(e.im_id)), []).append(FinalPose(int(e.obj_id), float(e.score),
                                                                             np.asarray(e.R), np.asarray(e.t), s))
    return out


def ensemble_loss_classes(ds, res, cache, stages, cands_by_image: dict, gt_by_scene: dict, image_keys) -> dict:
    """The ensemble's ``"loss_classes"`` entry over the evaluated target images ``image_keys``."""
    from bopbench.evaluation.image_errors import object_models
    from bopbench.evaluation.loss_classes import image_records, loss_classes
    from bopbench.evaluation.settings import EvalSettings

    want: dict[tuple, dict] = {}
    for t in ds.targets_bop19():
        want.setdefault((t.scene_id, t.im_id), {})[t.obj_id] = t.inst_count
    finals = final_poses_by_image(res)
    images = []
    for key in (tuple(int(v) for v in k) for k in image_keys):
        cands = cands_by_image.get(key, ())
        recs = candidate_records(cache, stages, res.image_keys.get(key), cands)
        images.append(image_records(ds, gt_by_scene, key, want.get(key, {}), finals.get(key, []), recs))
    objs = sorted({o for w in want.values() for o in w})
    return loss_classes(images, object_models(ds, objs, EvalSettings()), res.ensemble)
