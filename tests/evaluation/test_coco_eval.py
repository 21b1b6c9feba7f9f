"""BOP22 segmentation / 2D detection AP (evaluation/coco_eval.py, datasets/coco_gt.py): the fork's
``ignore`` semantics on PyPI's COCOeval, the GT built from the masks, bad input named by entry with
nothing written, an empty file, and the CLI."""
from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest

from bopbench.core.rle import mask_to_rle, rle_encode_string
from bopbench.datasets.coco_gt import build_scene_gt_coco, gt_source, mask_files, scene_gt_coco, target_image_ids
from bopbench.evaluation.coco_eval import SCORE_KEYS, coco_stats, evaluate_coco
from bopbench.pipelines.cli import main


def _box_ann(i, x, ignore=False):
    return {"id": i, "image_id": 0, "category_id": 1, "iscrowd": 0, "area": 100.0, "bbox": [x, 0, 10, 10],
            "ignore": ignore}


class TestForkIgnore:
    """The fork keeps a GT annotation's ``ignore`` flag; PyPI's COCOeval alone replaces it by iscrowd."""

    GT = {"images": [{"id": 0, "width": 100, "height": 100}], "categories": [{"id": 1, "name": "1"}],
          "annotations": [_box_ann(1, 0), _box_ann(2, 50, ignore=True)]}
    DT = [{"image_id": 0, "category_id": 1, "bbox": [0, 0, 10, 10], "score": 0.9}]

    def test_an_ignored_gt_left_undetected_costs_nothing(self):
        assert coco_stats(json.loads(json.dumps(self.GT)), [dict(d) for d in self.DT], "bbox")["AP"] == pytest.approx(1.0)

    def test_plain_pypi_cocoeval_would_count_it(self):
        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval

        gt = COCO()
        gt.dataset = json.loads(json.dumps(self.GT))
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes([dict(d) for d in self.DT]), "bbox")
        ev.evaluate(), ev.accumulate(), ev.summarize()
        assert ev.stats[0] < 0.6  # recall 1/2: the difference the adaptation removes

    def test_a_detection_of_an_ignored_gt_is_no_false_positive(self):
        dt = self.DT + [{"image_id": 0, "category_id": 1, "bbox": [50, 0, 10, 10], "score": 0.95}]
        assert coco_stats(json.loads(json.dumps(self.GT)), dt, "bbox")["AP"] == pytest.approx(1.0)


class TestGroundTruth:
    def test_built_from_the_masks(self, tiny_ds):
        sid = tiny_ds.scene_ids[0]
        gt = build_scene_gt_coco(tiny_ds, sid, target_image_ids(tiny_ds, sid), mask_files(tiny_ds))
        assert gt_source(tiny_ds, sid) == "shipped"  # `bopbench synth` writes it, from the same masks
        assert scene_gt_coco(tiny_ds, sid) == json.loads(json.dumps(gt))
        im_ids = [im["id"] for im in gt["images"]]
        assert im_ids == list(dict.fromkeys(t.im_id for t in tiny_ds.targets_bop19() if t.scene_id == sid))
        assert [c["id"] for c in gt["categories"]] == tiny_ds.obj_ids
        by_im = {}
        for a in gt["annotations"]:
            by_im.setdefault(a["image_id"], []).append(a)
        for im_id, anns in by_im.items():
            infos = tiny_ds.gt_info(sid, im_id)
            for inst, a in enumerate(anns):  # every instance of the tiny set is visible
                vis = tiny_ds.mask_visib(sid, im_id, inst)
                assert a["area"] == vis.sum() and a["segmentation"] == mask_to_rle(vis)
                ys, xs = np.nonzero(tiny_ds.mask(sid, im_id, inst))
                assert a["bbox"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
                assert a["ignore"] == (infos[inst].visib_fract < 0.1)
        assert [a["id"] for a in gt["annotations"]] == list(range(1, len(gt["annotations"]) + 1))

    def test_empty_and_barely_visible_instances(self, tiny_ds):
        sid = tiny_ds.scene_ids[0]
        im_id = tiny_ds.targets_bop19()[0].im_id
        n = len(tiny_ds.gt(sid, im_id))
        empty = np.zeros((480, 640), bool)
        one = empty.copy()
        one[5, 7] = True
        masks = lambda s, i: [(one, empty)] + [(empty, one)] + [(one, one)] * (n - 2)  # noqa: E731
        gt = build_scene_gt_coco(tiny_ds, sid, [im_id], masks, "amodal")
        assert len(gt["annotations"]) == n - 2  # no visible pixel / no full pixel: left out
        modal = build_scene_gt_coco(tiny_ds, sid, [im_id], masks, "modal")
        assert len(modal["annotations"]) == n - 1 and modal["annotations"][0]["bbox"] == [7, 5, 1, 1]


def _det(**kw):
    m = np.zeros((480, 640), bool)
    m[10:20, 30:50] = True
    d = {"scene_id": 1, "image_id": 0, "category_id": 1, "score": 0.5, "bbox": [30, 10, 20, 10],
         "segmentation": mask_to_rle(m), "time": 0.2}
    d.update(kw)
    return d


def _write(tmp_path, content, name="x_synth-test.json"):
    p = tmp_path / name
    p.write_text(content if isinstance(content, str) else json.dumps(content))
    return p


def _eval(capsys, root, path, *extra):
    code = main(["eval", "--bop-root", str(root), "--task", "segmentation", "--results", str(path), *map(str, extra)])
    return code, capsys.readouterr()


class TestBadInput:
    @pytest.mark.parametrize("bad, where", [
        ({"segmentation": {"counts": [0, 10], "size": [10, 1]}}, "segmentation.size"),
        ({"segmentation": {"counts": "@@@", "size": [480, 640]}}, "segmentation.counts"),
        ({"segmentation": {"counts": rle_encode_string([5, 3]), "size": [480, 640]}}, "segmentation.counts"),
        ({"category_id": 99}, "category_id"),
        ({"score": math.nan}, "score"),
        ({"bbox": [1, 2, math.nan, 4]}, "bbox"),
        ({"time": math.inf}, "time"),
    ])
    def test_named_by_file_and_entry_nothing_written(self, capsys, tmp_path, tiny_root, bad, where):
        p = _write(tmp_path, [_det(), _det(**bad)])
        code, out = _eval(capsys, tiny_root, p, "--eval-path", tmp_path / "ev")
        assert code == 2
        assert str(p) in out.err and f"entry 1 [{where}" in out.err
        assert not (tmp_path / "ev").exists()

    def test_not_a_list(self, capsys, tmp_path, tiny_root):
        p = _write(tmp_path, {"scene_id": 1})
        code, out = _eval(capsys, tiny_root, p, "--eval-path", tmp_path / "ev")
        assert code == 2 and "expected a JSON list" in out.err and str(p) in out.err
        assert not (tmp_path / "ev").exists()

    def test_two_times_for_one_image(self, capsys, tmp_path, tiny_root):
        p = _write(tmp_path, [_det(), _det(time=0.9)])
        code, out = _eval(capsys, tiny_root, p)
        assert code == 2 and "entry 1 [time]" in out.err and "entry 0" in out.err

    def test_a_bad_second_file_writes_nothing_for_the_first(self, capsys, tmp_path, tiny_root):
        good = _write(tmp_path, [_det()], "a_synth-test.json")
        bad = _write(tmp_path, [_det(score=None)], "b_synth-test.json")
        code = main(["eval", "--bop-root", str(tiny_root), "--task", "segmentation", "--results", str(good),
                     str(bad), "--eval-path", str(tmp_path / "ev")])
        assert code == 2 and not (tmp_path / "ev").exists()


class TestScores:
    def test_empty_file_scores_zero_with_one_warning(self, tmp_path, tiny_ds):
        p = _write(tmp_path, [])
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            res = evaluate_coco(tiny_ds, p, "segmentation")
        assert len(w) == 1 and str(p) in str(w[0].message)
        assert res["AP"] == 0.0 and res["AR100"] == 0.0 and res["average_time_per_image"] == -1.0

    def test_oracle_masks_score_one_and_off_target_detections_are_dropped(self, tmp_path, tiny_ds):
        dets = []
        for sid in tiny_ds.scene_ids:
            for a in scene_gt_coco(tiny_ds, sid)["annotations"]:
                dets.append({"scene_id": sid, "image_id": a["image_id"], "category_id": a["category_id"], "score": 1,
                             "bbox": a["bbox"], "segmentation": a["segmentation"], "time": 0.1})
        dets.append(dict(dets[0], image_id=4242))  # no target image
        res = evaluate_coco(tiny_ds, _write(tmp_path, dets), "segmentation")
        assert res["AP"] == pytest.approx(1.0) and res["AR100"] == 1.0 and res["n_detections_evaluated"] == len(dets) - 1
        assert res["average_time_per_image"] == pytest.approx(0.1)

    def test_cli_json_and_scores_file(self, capsys, tmp_path, tiny_root):
        src = tiny_root / "synth" / "detections" / "tight" / "tight_synth-test.json"
        code = main(["eval", "--bop-root", str(tiny_root), "--task", "detection2d", "--bbox-type", "modal",
                     "--results", str(src), "--eval-path", str(tmp_path), "--json"])
        res = json.loads(capsys.readouterr().out)
        assert code == 0 and res["ann_type"] == "bbox" and res["bbox_type"] == "modal"
        text = (tmp_path / "tight_synth-test" / "scores_bop22_coco_bbox_modal.json").read_text()
        assert json.loads(text) == {k: res[k] for k in SCORE_KEYS + ("average_time_per_image",)}
        assert text.startswith('{\n  "AP": ') and not text.endswith("\n")


def test_rendered_masks_match_the_generators(tiny_ds):
    """The masks computed from GT poses and depth (calc_gt_masks.py's way) against the generator's own:
    the full masks are the same renders; the visible ones differ only where depth noise exceeds δ."""
    from bopbench.datasets.gt_masks import rendered_masks

    masks = rendered_masks(tiny_ds)
    sid = tiny_ds.scene_ids[0]
    ious = []
    for im_id in tiny_ds.image_ids(sid):
        for inst, (full, visib) in enumerate(masks(sid, im_id)):
            assert np.array_equal(full, tiny_ds.mask(sid, im_id, inst))
            ref = tiny_ds.mask_visib(sid, im_id, inst)
            ious.append((visib & ref).sum() / (visib | ref).sum())
    assert min(ious) > 0.75 and np.mean(ious) > 0.95


class TestOracle:
    def test_one_detection_per_visible_instance_scoring_one(self, tiny_ds, tmp_path):
        from bopbench.datasets.detections import read_detections
        from bopbench.datasets.oracle import oracle_detections_file
        from bopbench.pipelines.run import find_detections

        path = find_detections(tiny_ds, "gt", {}, tmp_path)
        assert path == oracle_detections_file(tiny_ds, tmp_path) and path.name.startswith("gt_synth-test_")
        dets = read_detections(path)
        n_visible = sum(i.px_count_visib > 0 for t in {(t.scene_id, t.im_id) for t in tiny_ds.targets_bop19()}
                        for i in tiny_ds.gt_info(*t))
        assert len(dets) == n_visible and {d.score for d in dets} == {1.0} and {d.time for d in dets} == {0.0}
        res = evaluate_coco(tiny_ds, path, "segmentation")
        assert res["AP"] == pytest.approx(1.0) and res["AR100"] == 1.0

    def test_an_explicit_file_wins(self, tiny_ds, tmp_path):
        from bopbench.pipelines.run import find_detections

        own = _write(tmp_path, [_det()], "gt_synth-test.json")
        assert find_detections(tiny_ds, "gt", {"gt": own}, tmp_path) == own


# np.mean of these arrays under numpy 1.26.4 (the toolkit's environment pins numpy < 2): recorded there
# because numpy 2 sums in another order (the two last cases differ in the last bit under numpy 2.4)
NUMPY1_MEANS = [(0, 5, 0.3398623934921321), (1, 100, 0.06596538145229669), (2, 129, 0.12329937148289752),
                (3, 9090, 0.43000460215783987), (4, 20000, 0.414902279304486), (5, 65537, 0.3464080622300298)]


@pytest.mark.parametrize("seed, n, mean", NUMPY1_MEANS)
def test_means_as_numpy1_sums(seed, n, mean):
    from bopbench.evaluation.coco_eval import np1_mean

    a = np.random.default_rng(seed).random(n) * np.random.default_rng(seed + 10).random()
    assert np1_mean(a) == mean
