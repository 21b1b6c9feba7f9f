"""BOP22 segmentation and 2D detection of unseen objects (tasks 5/6): COCO AP of a detections file.

What the official toolkit's ``scripts/eval_bop22_coco.py`` computes, with pycocotools' ``COCOeval``
(the reference implementation, used here, not re-implemented):

- the GT of every scene holding a target (``test_targets_bop19.json`` unless another targets file is
  named), in the targets file's scene order: ``scene_gt_coco.json`` (``scene_gt_coco_modal.json``
  for ``bbox`` with modal boxes; see :mod:`bopbench.datasets.coco_gt`), its images and annotations
  kept for the target images only; a target image without annotations stays (its detections are
  false positives); detections of images that are not targets are dropped;
- detections with an empty ``segmentation`` (``segm``) or ``bbox`` (``bbox``) are dropped;
- the scenes are merged into one COCO set: the image ids of each scene shifted past the largest id
  so far, so the images are evaluated scene by scene, ``im_id`` within a scene, and detections of
  equal score keep their file order (the order ``COCOeval`` breaks ties in);
- ``COCOeval(gt, dt, ann_type)`` over the sorted image ids: evaluate, accumulate, summarize; its 12
  stats are the keys ``AP, AP50, AP75, AP_small, AP_medium, AP_large, AR1, AR10, AR100, AR_small,
  AR_medium, AR_large``; ``average_time_per_image`` is the mean over the file's images of their
  ``time`` (-1.0 when an entry has none or a negative one).

The toolkit runs a fork of pycocotools (MartinSmeyer/cocoapi) that differs from PyPI's release in
what matters here in two ways, and both are met by how the inputs are given to PyPI's classes:
its ``COCO()`` takes a dict (here the dict is set as the object's ``dataset`` and indexed), and its
``COCOeval`` keeps a GT annotation's own ``ignore`` flag (BOP: visible fraction < 0.1) where PyPI's
replaces it by ``iscrowd``: :class:`ToolkitCOCOeval` puts the annotation's flag back after PyPI's
preparation step. The toolkit's environment pins numpy < 2, whose mean sums in another order than
numpy 2's: COCOeval's summary runs with numpy 1.x's summation (:func:`np1_mean`), so the scores
are the toolkit's to the last bit.

Where the toolkit gives no number bopbench gives COCOeval's: a file with no detection on a target
image (the toolkit refuses an empty file, and writes -1.0 for a file whose detections all fall
outside the targets) scores what COCOeval computes for no detections (AP 0 where there is GT), with
one warning.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path

import numpy as np

from bopbench.core.errors import DataError
from bopbench.core.quiet import quiet_stdout

TASKS = {"segmentation": "segm", "detection2d": "bbox"}
"""``bopbench eval --task`` -> COCO annotation type."""
SCORE_KEYS = ("AP", "AP50", "AP75", "AP_small", "AP_medium", "AP_large",
              "AR1", "AR10", "AR100", "AR_small", "AR_medium", "AR_large")
"""The toolkit's names of COCOeval's 12 stats, in their order."""
TIME_KEY = "average_time_per_image"


def scores_file_name(ann_type: str, bbox_type: str = "amodal") -> str:
    """``scores_bop22_coco_segm.json``, ``..._bbox.json`` or ``..._bbox_modal.json``."""
    modal = "_modal" if ann_type == "bbox" and bbox_type == "modal" else ""
    return f"scores_bop22_coco_{ann_type}{modal}.json"


def _toolkit_cocoeval():
    from pycocotools.cocoeval import COCOeval

    class ToolkitCOCOeval(COCOeval):
        """PyPI's ``COCOeval`` whose preparation keeps each GT annotation's ``ignore`` flag (default 0)
        and reads ``iscrowd`` as a flag of its own, as the toolkit's pinned fork does."""

        def _prepare(self):
            anns = self.cocoGt.anns
            flags = {i: (a["ignore"] if "ignore" in a else 0, "iscrowd" in a and a["iscrowd"]) for i, a in anns.items()}
            super()._prepare()
            for gts in self._gts.values():
                for g in gts:
                    g["ignore"], g["iscrowd"] = flags[g["id"]]

    return ToolkitCOCOeval


# numpy 1.x sums a contiguous float64 array in chunks of its buffer size, each chunk pairwise in blocks
# of 128 with 8 running sums; numpy 2 orders the additions otherwise (the last bit of a mean differs)
_NP1_BUFSIZE = 8192
_NP1_BLOCK = 128


def _np1_pairwise_sum(a: np.ndarray) -> float:
    n = len(a)
    if n < 8:
        return float(np.cumsum(a)[-1]) if n else 0.0
    if n <= _NP1_BLOCK:
        m = n - n % 8
        r = np.cumsum(a[:m].reshape(-1, 8), axis=0)[-1]  # cumsum: strictly left to right
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        for x in a[m:]:
            res += x
        return float(res)
    n2 = n // 2
    n2 -= n2 % 8
    return _np1_pairwise_sum(a[:n2]) + _np1_pairwise_sum(a[n2:])


def np1_mean(a) -> float:
    """``np.mean`` of a 1-D float64 array as numpy 1.x computes it, bit for bit (the toolkit's
    environment pins numpy < 2; COCOeval's summary is a mean of its precision / recall arrays)."""
    a = np.ascontiguousarray(a, dtype=np.float64).ravel()
    if not len(a):
        return float(np.mean(a))
    total = 0.0
    for k in range(0, len(a), _NP1_BUFSIZE):
        total += _np1_pairwise_sum(a[k:k + _NP1_BUFSIZE])
    return total / len(a)


class _Numpy1Means:
    """The ``numpy`` module as pycocotools' cocoeval sees it while it summarizes: :func:`np1_mean` as
    its mean, everything else numpy's own."""

    def __getattr__(self, name):
        return getattr(np, name)

    mean = staticmethod(np1_mean)


def _coco(dataset: dict):
    """A pycocotools ``COCO`` of an in-memory dataset dict (PyPI's reads only files)."""
    from pycocotools.coco import COCO

    c = COCO()
    c.dataset = dataset
    c.createIndex()
    return c


# -- inputs -------------------------------------------------------------------------------------

def target_images(targets) -> dict[int, dict[int, None]]:
    """``{scene_id: {im_id: None}}`` of the targets, both in the targets' order of appearance."""
    out: dict[int, dict[int, None]] = {}
    for t in targets:
        out.setdefault(int(t.scene_id), {}).setdefault(int(t.im_id), None)
    return out


def _kept(result: dict, ann_type: str) -> bool:
    return bool(result.get("segmentation") if ann_type == "segm" else result.get("bbox"))


def merged_inputs(gt_scenes: list[tuple[int, dict]], images: dict[int, dict[int, None]], results: list[dict],
                  ann_type: str) -> tuple[dict, list[dict]]:
    """One COCO GT dict and results list of all target scenes (see the module docstring).

    Args:
        gt_scenes: ``[(scene_id, scene GT dict)]`` in the targets' scene order.
        images: :func:`target_images`.
        results: the file's entries (not modified: the merged results are copies).
    """
    gt: dict = {"images": [], "annotations": [], "categories": []}
    merged: list[dict] = []
    img_off = ann_off = 0
    for n, (scene_id, scene) in enumerate(gt_scenes):
        keep = images[scene_id]
        imgs = [dict(im) for im in scene["images"] if im["id"] in keep]
        anns = [dict(a) for a in scene["annotations"] if a["image_id"] in keep]
        if n:
            img_off = max((im["id"] for im in gt["images"]), default=-1) + 1
            ann_off = max((a["id"] for a in gt["annotations"]), default=-1) + 1
        for c in scene.get("categories", []):
            if c not in gt["categories"]:
                gt["categories"].append(c)
        gt["images"] += [dict(im, id=im["id"] + img_off) for im in imgs]
        gt["annotations"] += [dict(a, id=a["id"] + ann_off, image_id=a["image_id"] + img_off) for a in anns]
        merged += [dict(r, image_id=r["image_id"] + img_off) for r in results
                   if r["scene_id"] == scene_id and r["image_id"] in keep and _kept(r, ann_type)]
    return gt, merged


def average_time(results: list[dict]) -> float:
    """Mean over the images of the file of their ``time`` (one per image); -1.0 if any is unknown."""
    times: dict[tuple[int, int], float] = {}
    for r in results:
        t = r.get("time", -1)
        if t < 0:
            return -1.0
        times.setdefault((r["scene_id"], r["image_id"]), t)
    return float(np.mean(list(times.values()))) if times else -1.0


def check_results(path: Path, results: list[dict], obj_ids, size_wh: tuple[int, int], ann_type: str) -> None:
    """DataError naming the file and the entry for an unknown ``category_id`` or a mask of another size."""
    known = set(int(o) for o in obj_ids)
    w, h = size_wh
    for i, r in enumerate(results):
        if r["category_id"] not in known:
            raise DataError(f"{path} entry {i} [category_id]: {r['category_id']} is no object of the dataset "
                            f"(obj_ids: {', '.join(map(str, sorted(known)))})")
        seg = r.get("segmentation")
        if seg and list(seg["size"]) != [h, w]:
            raise DataError(f"{path} entry {i} [segmentation.size]: {seg['size']} (H, W), but the dataset's "
                            f"images are {h}x{w} (H, W)")


# -- scoring ------------------------------------------------------------------------------------

def _binary_rles(results: list[dict], gt: dict) -> None:
    """Segmentations of results without a box as compressed RLE (the toolkit's ``ensure_rle_binary``)."""
    from pycocotools import mask as mask_utils

    size = {im["id"]: (im["height"], im["width"]) for im in gt["images"]}
    for r in results:
        if "bbox" not in r and isinstance(r["segmentation"].get("counts"), list):
            h, w = size[r["image_id"]]
            r["segmentation"] = mask_utils.frPyObjects(r["segmentation"], h, w)


def accumulated_cocoeval(gt: dict, results: list[dict], ann_type: str):
    """The COCOeval of merged inputs (:func:`merged_inputs`), evaluated and accumulated.

    With no result, COCOeval runs on an empty detection set. pycocotools' printing is swallowed.
    """
    with quiet_stdout():
        coco_gt = _coco(gt)
        if ann_type == "segm":
            _binary_rles(results, gt)
        if results:
            coco_dt = coco_gt.loadRes(results)
        else:
            coco_dt = _coco({"images": list(gt["images"]), "categories": list(gt["categories"]), "annotations": []})
        ev = _toolkit_cocoeval()(coco_gt, coco_dt, ann_type)
        ev.params.imgIds = sorted(coco_gt.getImgIds())
        ev.evaluate()
        ev.accumulate()
    return ev


def coco_stats(gt: dict, results: list[dict], ann_type: str) -> dict[str, float]:
    """COCOeval's 12 stats of merged inputs (:func:`merged_inputs`), keyed by :data:`SCORE_KEYS`."""
    ev = accumulated_cocoeval(gt, results, ann_type)
    with quiet_stdout():
        _summarize(ev)
    return {k: float(v) for k, v in zip(SCORE_KEYS, ev.stats)}


def _summarize(ev) -> None:
    """``ev.summarize()`` with numpy 1.x's means (see :class:`_Numpy1Means`)."""
    from unittest import mock

    import pycocotools.cocoeval as cocoeval

    with mock.patch.object(cocoeval, "np", _Numpy1Means()):
        ev.summarize()


def evaluate_coco(ds, detections: Path | str, task: str = "segmentation", bbox_type: str = "amodal",
                  targets_filename: str | None = None) -> dict:
    """Score one detections file on dataset ``ds`` as ``eval_bop22_coco.py`` does.

    Returns ``{AP.., AR.., average_time_per_image, task, ann_type, bbox_type, dataset,
    n_detections, n_detections_evaluated, n_images, gt_sources}``. Raises DataError for bad input
    (naming the file and the entry) or missing GT.
    """
    from bopbench.datasets.bop import parse_targets
    from bopbench.datasets.coco_gt import gt_source, image_size, scene_gt_coco
    from bopbench.datasets.detections import read_coco_results

    if task not in TASKS:
        raise DataError(f"task {task!r}: expected one of {', '.join(TASKS)}")
    ann_type = TASKS[task]
    path = Path(detections)
    results = read_coco_results(path, ann_type)
    check_results(path, results, ds.obj_ids, image_size(ds), ann_type)
    # the toolkit's eval_bop22_coco.py reads the BOP19 targets file by default
    targets = ds.path / targets_filename if targets_filename else ds.targets_file("localization")
    images = target_images(parse_targets(targets, bop24=True))
    gt_scenes = [(s, scene_gt_coco(ds, s, bbox_type, im_ids=list(images[s]))) for s in images]
    gt, merged = merged_inputs(gt_scenes, images, results, ann_type)
    _check_images(path, gt, merged)
    if not merged:
        warnings.warn(f"{path}: no {ann_type} detection on a target image: AP 0 where there is GT "
                      f"(the official toolkit refuses an empty file and writes -1.0 for such a file)", stacklevel=2)
    scores = coco_stats(gt, merged, ann_type)
    scores[TIME_KEY] = average_time(results)
    scores.update(task=task, ann_type=ann_type, bbox_type=bbox_type, dataset=ds.name,
                  n_detections=len(results), n_detections_evaluated=len(merged), n_images=len(gt["images"]),
                  gt_sources=sorted({gt_source(ds, s, bbox_type) for s in images}))
    return scores


def _check_images(path: Path, gt: dict, merged: list[dict]) -> None:
    have = {im["id"] for im in gt["images"]}
    missing = {r["image_id"] for r in merged} - have
    if missing:
        raise DataError(f"{path}: detections on target images that the scene's GT COCO file does not list "
                        f"(merged image ids {sorted(missing)[:5]}); rebuild scene_gt_coco.json for the targets")


def toolkit_scores(res: dict) -> dict[str, float]:
    """The keys the toolkit's scores file holds (the 12 stats and the average time)."""
    return {k: res[k] for k in SCORE_KEYS + (TIME_KEY,)}


def write_scores(eval_path: Path | str, detections: Path | str, res: dict) -> Path:
    """Write ``EVAL_PATH/<result name>/scores_bop22_coco_<ann type>[_modal].json`` in the toolkit's text
    layout (written beside and renamed into place: never half-written). Returns the path."""
    from bopbench.evaluation.scores_file import result_name, toolkit_json

    out = Path(eval_path) / result_name(detections) / scores_file_name(res["ann_type"], res["bbox_type"])
    tmp = out.with_name(out.name + ".part")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(toolkit_json(toolkit_scores(res)), encoding="utf-8")
        os.replace(tmp, out)
    except OSError as exc:
        raise DataError(f"{out}: cannot write the scores file ({exc}); check --eval-path") from None
    return out


def format_coco_table(res: dict) -> str:
    """The readable summary of :func:`evaluate_coco` (``bopbench eval --task segmentation|detection2d``)."""
    what = "segmentation" if res["ann_type"] == "segm" else f"2D detection ({res['bbox_type']} boxes)"
    lines = [f"BOP22 {what} — dataset {res['dataset']}: {res['n_detections_evaluated']} of "
             f"{res['n_detections']} detections on {res['n_images']} target images"]
    for k in SCORE_KEYS + (TIME_KEY,):
        lines.append(f"  {k:<22}  {res[k]:.4f}")
    return "\n".join(lines)
