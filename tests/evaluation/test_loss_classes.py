"""Loss classes (evaluation/loss_classes.py): every target in exactly one class, each class built on
purpose from real GT masks and poses, hand-made candidate records, and real MSSD computations."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bopbench.datasets.coco_gt import targets_gt_coco
from bopbench.datasets.types import Estimate
from bopbench.evaluation.bop19 import evaluate_bop19
from bopbench.evaluation.image_errors import object_models
from bopbench.evaluation.loss_classes import (CLASSES, CORRECT_MSSD_TH, CandidateRecord, FinalPose, classify_image,
                                              ensemble_gain, evaluator_matches, image_records, loss_classes,
                                              summarize)
from bopbench.evaluation.settings import EvalSettings


@pytest.fixture(scope="module")
def three(tiny_ds):
    """(image records with no candidates nor poses, target, models, COCO GT) of an image whose
    target object has 3 instances."""
    t = next(t for t in tiny_ds.targets_bop19() if t.inst_count == 3)
    key = (t.scene_id, t.im_id)
    want = {u.obj_id: u.inst_count for u in tiny_ds.targets_bop19() if (u.scene_id, u.im_id) == key}
    gt = targets_gt_coco(tiny_ds)
    img = image_records(tiny_ds, gt, key, want, [], [])
    return img, t, object_models(tiny_ds, sorted(want), EvalSettings()), gt


def _shifted(img, g, models, frac):
    """GT ``g``'s pose moved along x by ``frac`` x the diameter (MSSD = frac x diameter exactly)."""
    d = models[int(img.gt_obj[g])].diameter
    return img.gt_R[g], img.gt_t[g] + np.array([frac * d, 0.0, 0.0])


def _cand(img, g_mask, obj, hyps, hyp_index=0, refined=None, seg="a"):
    R = np.array([h[0] for h in hyps]).reshape(-1, 3, 3)
    t = np.array([h[1] for h in hyps]).reshape(-1, 3)
    return CandidateRecord(obj, seg, 0, img.masks[g_mask], R, t, hyp_index,
                           None if refined is None else refined[0], None if refined is None else refined[1])


def _class_of(img, g, models, finals=(), cands=()):
    rows, _ = classify_image(dataclasses.replace(img, finals=tuple(finals), candidates=tuple(cands)), models)
    return next(r[4] for r in rows if r[3] == g)


def test_each_class_on_purpose(three):
    img, t, models, _ = three
    g0, g1 = [int(g) for g in np.flatnonzero(img.valid & (img.gt_obj == t.obj_id))][:2]
    o = t.obj_id
    right, wrong, near = (_shifted(img, g0, models, f) for f in (0.1, 0.5, 0.25))
    assert 0.1 < CORRECT_MSSD_TH < 0.25  # ``near`` is wrong, ``right`` is right
    assert _class_of(img, g0, models, [FinalPose(o, 1.0, *right)]) == "correct"
    assert _class_of(img, g0, models, [FinalPose(o, 1.0, *near)]) == "no_mask"  # and no candidate at all
    assert _class_of(img, g0, models, cands=[_cand(img, g1, o, [right], refined=right)]) == "no_mask"  # another's mask
    good = lambda hyps, k=0, ref=wrong: _cand(img, g0, o, hyps, k, ref)  # noqa: E731
    assert _class_of(img, g0, models, [FinalPose(o, 1.0, *wrong)], [good([right], ref=right)]) == "nms"
    assert _class_of(img, g0, models, cands=[good([right, wrong])]) == "refinement"
    assert _class_of(img, g0, models, cands=[good([wrong, right])]) == "selection"
    assert _class_of(img, g0, models, cands=[good([right, wrong], k=1)]) == "selection"
    assert _class_of(img, g0, models, cands=[good([wrong, near])]) == "coarse"
    assert _class_of(img, g0, models, cands=[good([])]) == "coarse"  # a skipped candidate: no hypothesis
    # the right pose of a good mask of *another* object is not this target's
    assert _class_of(img, g0, models, cands=[dataclasses.replace(good([right], ref=right), obj_id=o + 1000)]) == "no_mask"


def test_classes_add_up_and_summarize(three):
    img, t, models, _ = three
    gs = [int(g) for g in np.flatnonzero(img.valid & (img.gt_obj == t.obj_id))]
    o = t.obj_id
    finals = [FinalPose(o, 0.9, *_shifted(img, gs[0], models, 0.05), "a"),
              FinalPose(o, 0.8, *_shifted(img, gs[1], models, 0.6), "b")]
    cands = [_cand(img, gs[1], o, [_shifted(img, gs[1], models, 0.05)], refined=_shifted(img, gs[1], models, 0.6))]
    loss = loss_classes([dataclasses.replace(img, finals=tuple(finals), candidates=tuple(cands))], models, ("a", "b"))
    n = int(img.valid.sum())
    assert loss["n_targets"] == n == sum(loss["counts"].values()) == len(loss["targets"]["rows"])
    assert loss["per_object"][o] == dict(dict.fromkeys(CLASSES, 0), correct=1, refinement=1, no_mask=1)
    assert loss["per_object_shares"][o]["correct"] == pytest.approx(1 / t.inst_count)
    assert loss["counts"]["no_mask"] == n - 2 and loss["wrong_pose"] == 1
    assert loss["mask_ceiling"] == pytest.approx(2 / n)
    by_gt = {r[3]: r for r in loss["targets"]["rows"]}
    assert by_gt[gs[0]][4:] == ["correct", "a"] and by_gt[gs[1]][4:] == ["refinement", "b"]  # the nearest final pose
    assert by_gt[gs[2]][4:] == ["no_mask", "b"] or by_gt[gs[2]][4:] == ["no_mask", "a"]
    assert loss["pose_sources"] == {"a": {"poses": 1, "correct": 1, "pose_share": 0.5, "correct_share": 1.0},
                                    "b": {"poses": 1, "correct": 0, "pose_share": 0.5, "correct_share": 0.0}}


def test_matching_is_the_evaluators(tiny_ds, three):
    """On every target image of the tiny set: poses near each GT (some right, some wrong, some duplicated,
    scores shuffled), matched here and by the BOP19 evaluator at the same threshold: equal counts."""
    _, _, _, gt = three
    rng = np.random.default_rng(3)
    want: dict = {}
    for u in tiny_ds.targets_bop19():
        want.setdefault((u.scene_id, u.im_id), {})[u.obj_id] = u.inst_count
    models = object_models(tiny_ds, tiny_ds.obj_ids, EvalSettings())
    ests, n_here = [], 0
    for key, inst in want.items():
        img = image_records(tiny_ds, gt, key, inst, [], [])
        finals = [FinalPose(int(img.gt_obj[g]), float(rng.random()),
                            *_shifted(img, g, models, float(rng.choice([0.05, 0.15, 0.19, 0.3]))))
                  for g in range(len(img.gt_obj)) for _ in range(int(rng.integers(1, 3)))]
        matched, correct = evaluator_matches(dataclasses.replace(img, finals=tuple(finals)), models)
        assert sum(correct) == len(matched)
        n_here += len(matched)
        ests += [Estimate(key[0], key[1], f.obj_id, f.score, f.R, f.t, -1.0) for f in finals]
    _, m = evaluate_bop19(tiny_ds, ests, metrics=("mssd",), progress=False, return_matches=True)
    col = int(round(CORRECT_MSSD_TH / 0.05)) - 1
    assert 0 < n_here == int(m.tp["mssd"][:, :, col].sum()) < int(m.n_targets.sum())


def test_gain_of_a_segmenter():
    fields = ["scene_id", "im_id", "obj_id", "gt_id", "class", "pose_from"]
    rows = lambda cs: {"targets": {"fields": fields, "rows": [[1, 2, 3, g, *c] for g, c in enumerate(cs)]}}  # noqa: E731
    base = rows([("correct", "a"), ("no_mask", ""), ("coarse", "a"), ("correct", "a"), ("correct", "a")])
    more = rows([("correct", "a"), ("correct", "b"), ("correct", "b"), ("nms", "b"), ("nms", "a")])
    assert ensemble_gain(base, more, "b") == {"newly_correct": 2, "lost": 2, "lost_to_added": 1, "net": 0,
                                              "n_targets": 5}
    assert summarize([tuple(r) for r in more["targets"]["rows"]])["counts"]["nms"] == 2
