"""Mask scores of ingested candidates (evaluation/coco_masks.py): COCOeval's AP, the resampled AP
with all weights 1 equal to it, per-object APs, intervals."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bopbench.datasets.coco_gt import targets_gt_coco
from bopbench.evaluation import coco_masks as cm
from bopbench.evaluation.coco_eval import accumulated_cocoeval, evaluate_coco, merged_inputs


@pytest.fixture(scope="module")
def noisy(tiny_ds):
    path = tiny_ds.path / "detections" / "noisy" / "noisy_synth-test.json"
    images = sorted({(t.scene_id, t.im_id) for t in tiny_ds.targets_bop19()})
    return path, json.loads(path.read_text()), images, targets_gt_coco(tiny_ds)


def test_equals_the_eval_commands_ap(tiny_ds, noisy):
    path, results, images, gt = noisy
    seg = cm.mask_scores(gt, images, results, n_boot=50)
    assert seg["segAP"] == evaluate_coco(tiny_ds, path, "segmentation")["AP"]
    assert seg["boxAP"] == evaluate_coco(tiny_ds, path, "detection2d")["AP"]
    assert seg["segAP_ci_low"] < seg["segAP"] < seg["segAP_ci_high"]
    valid = [v["segAP"] for v in seg["per_object"].values() if v["segAP"] >= 0]
    assert seg["segAP"] == pytest.approx(np.mean(valid))


def test_a_resample_of_weights_one_is_the_ap_and_weights_matter(noisy):
    _, results, images, gt = noisy
    org = {}
    for s, im in images:
        org.setdefault(s, {})[im] = None
    ev = accumulated_cocoeval(*merged_inputs([(s, gt[s]) for s in org], org, [dict(r) for r in results], "segm"),
                              "segm")
    ap = cm._ap(ev.eval["precision"])
    assert cm._resampled_ap(ev, np.ones(len(images), np.int64)) == ap
    w = np.zeros(len(images), np.int64)
    w[0] = len(images)  # one image drawn every time: the AP of that image alone
    one = cm.mask_scores(gt, images[:1], [r for r in results if (r["scene_id"], r["image_id"]) == images[0]], n_boot=0)
    assert cm._resampled_ap(ev, w) == pytest.approx(one["segAP"])


def test_a_subset_of_images(noisy):
    _, results, images, gt = noisy
    sub = cm.mask_scores(gt, images[:2], results, n_boot=0)
    only = cm.mask_scores(gt, images[:2], [r for r in results if (r["scene_id"], r["image_id"]) in images[:2]], n_boot=0)
    assert sub == only and "segAP_ci_low" not in sub
