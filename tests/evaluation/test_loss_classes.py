"""Loss classes (evaluation/loss_classes.py): every target in exactly one class, each class built on
purpose from real GT masks and hand-made candidates and matching counts."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from bopbench.datasets.coco_gt import targets_gt_coco
from bopbench.evaluation.image_matches import Bop19Matches
from bopbench.evaluation.loss_classes import CORRECT_MSSD_TH, good_mask_counts, loss_classes


def _image_with_three(tiny_ds):
    """A target (scene, image, obj) with 3 instances, and the image's other targets."""
    for t in tiny_ds.targets_bop19():
        if t.inst_count == 3:
            return t, [u for u in tiny_ds.targets_bop19() if (u.scene_id, u.im_id) == (t.scene_id, t.im_id)]
    raise AssertionError("the tiny set has an object with 3 instances in one image")


def test_each_class_on_purpose(tiny_ds):
    t, im_targets = _image_with_three(tiny_ds)
    gt = targets_gt_coco(tiny_ds)
    anns = [a for a in gt[t.scene_id]["annotations"] if a["image_id"] == t.im_id]
    mine = [a for a in anns if a["category_id"] == t.obj_id]
    shifted = dict(mine[0]["segmentation"], counts=[480 * 600, 480 * 40])  # the last 40 columns
    cands = [SimpleNamespace(obj_id=t.obj_id, mask_rle=mine[0]["segmentation"]),
             SimpleNamespace(obj_id=t.obj_id, mask_rle=mine[1]["segmentation"]),
             SimpleNamespace(obj_id=t.obj_id, mask_rle=shifted)]
    good = good_mask_counts(tiny_ds, gt, {(t.scene_id, t.im_id): cands}, tiny_ds.targets_bop19())
    assert good[(t.scene_id, t.im_id, t.obj_id)] == 2
    assert all(v == 0 for k, v in good.items() if k[2] != t.obj_id)  # no candidate of another object
    objs = sorted(u.obj_id for u in im_targets)
    n = np.array([[next(u.inst_count for u in im_targets if u.obj_id == o) for o in objs]])
    tp = np.zeros((1, len(objs), 10), np.int64)
    col = int(round(CORRECT_MSSD_TH / 0.05)) - 1
    tp[0, objs.index(t.obj_id), col] = 1  # one of the three posed right
    other = next(o for o in objs if o != t.obj_id)
    tp[0, objs.index(other), col] = 1  # posed right from no good mask
    m = Bop19Matches("synth", np.array([[t.scene_id, t.im_id]]), np.array(objs), n, {"mssd": tp}, ("mssd",))
    res = loss_classes(m, good)
    assert res["per_object"][t.obj_id] == {"correct": 1, "wrong_pose": 1, "no_mask": 1}
    assert res["per_object"][other]["correct"] == 1 and res["per_object"][other]["no_mask"] == n[0, objs.index(other)] - 1
    assert sum(res["counts"].values()) == res["n_targets"] == int(n.sum())
    assert res["mask_ceiling"] == (res["n_targets"] - res["counts"]["no_mask"]) / res["n_targets"]
