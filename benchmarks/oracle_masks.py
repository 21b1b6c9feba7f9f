"""Oracle masks for a BOP dataset with ground truth: an overlay BOP_ROOT whose extra segmenter's
detections are the GT visible masks, rendered from the GT poses with the dataset's models.

    python benchmarks/oracle_masks.py --bop-root ../shared/data/lmo-semireal --dataset lmo --out /tmp/lmo-oracle
    bopbench run --dataset lmo --bop-root /tmp/lmo-oracle --segmentation oracle ...

``--out`` becomes a BOP_ROOT holding ``<dataset>/``: a symlink to every entry of the source dataset
folder but ``detections/``, which is a real folder holding a symlink to every source segmenter's folder
(or file) and the new ``<name>/<name>_<dataset>-<split>.json`` (default name ``oracle``). Nothing is
written into the source. Image, depth and model files are the source's (symlinks), so the pipeline's
keys of the images and queries are the source's: a cache filled on the source is reused.

The masks are what the dataset's ground truth can give: the annotated objects rendered at their GT
poses (single-sample, as the synthetic generator renders its masks), each pixel labelled with the
nearest instance. Unannotated clutter (on LM-O the benchvise, the desk) is not rendered, so its
occlusion of the objects is missed: the masks can be larger than the true visible parts. The printed
summary compares the rendered visible pixel counts with ``scene_gt_info.json``'s ``px_count_visib``
(the dataset's own visibility, from real depth on LM-O).

Every instance with at least one visible pixel becomes a detection: category = its obj_id, score 1,
bbox = the mask's box, time 0 (an oracle takes no time), images = those of the BOP19 targets.
:class:`GTMasks` renders the GT visible masks of the annotated objects.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import numpy as np

DEFAULT_NAME = "oracle"


class GTMasks:
    """GT visible masks of one dataset's images: the annotated objects rendered at their GT poses.

    ``label(scene_id, im_id)`` is an (H, W) int16 map: per pixel the index into ``ds.gt(scene_id,
    im_id)`` of the visible instance, -1 where none is. One renderer per image size (single-sample:
    every pixel is labelled at its centre), the dataset's method models (``ds.model``).
    """

    def __init__(self, ds):
        self.ds = ds
        self._renderers: dict[tuple[int, int], object] = {}

    def _renderer(self, width: int, height: int):
        from bopbench.core.renderer import Renderer

        r = self._renderers.get((width, height))
        if r is None:
            r = self._renderers[(width, height)] = Renderer(width, height, msaa=False)
            for o in self.ds.obj_ids:
                r.add_mesh(o, self.ds.model(o))
        return r

    def label(self, scene_id: int, im_id: int) -> np.ndarray:
        gts = self.ds.gt(scene_id, im_id)
        cam = self.ds.camera(scene_id, im_id)
        h, w = self.ds.rgb(scene_id, im_id).shape[:2]
        if not gts:
            return np.full((h, w), -1, np.int16)
        res = self._renderer(w, h).render([(g.obj_id, g.R, g.t) for g in gts], cam.K, color=False, depth=False,
                                          masks=True)
        return res.visib_label


def target_images(ds) -> list[tuple[int, int]]:
    """(scene_id, im_id) of the BOP19 targets, sorted (``evaluation.bop24.target_images``' images)."""
    from bopbench.evaluation.bop24 import target_images as images_of

    return sorted(images_of(ds.targets_bop19()))


def oracle_detections(ds, images=None) -> tuple[list, list[dict]]:
    """The oracle detections of ``images`` (default: :func:`target_images`) and per GT instance a row
    ``{scene_id, im_id, obj_id, inst_idx, px_rendered, px_count_visib}`` (the latter None without
    ``scene_gt_info.json``)."""
    from bopbench.core.rle import mask_bbox, mask_to_rle
    from bopbench.datasets.types import Detection

    masks = GTMasks(ds)
    dets, rows = [], []
    for scene_id, im_id in (target_images(ds) if images is None else images):
        lab = masks.label(scene_id, im_id)
        infos = ds.gt_info(scene_id, im_id) if ds.gt_info_file(scene_id).exists() else None
        for i, g in enumerate(ds.gt(scene_id, im_id)):
            m = lab == i
            n = int(m.sum())
            rows.append(dict(scene_id=scene_id, im_id=im_id, obj_id=int(g.obj_id), inst_idx=i, px_rendered=n,
                             px_count_visib=int(infos[i].px_count_visib) if infos else None))
            if n:
                dets.append(Detection(scene_id=scene_id, image_id=im_id, category_id=int(g.obj_id), score=1.0,
                                      bbox=tuple(mask_bbox(m)), segmentation=mask_to_rle(m), time=0.0))
    return dets, rows


def _link(src: Path, dst: Path) -> None:
    dst.symlink_to(src.resolve(), target_is_directory=src.is_dir())


def build_overlay(bop_root: Path, dataset: str, out: Path, name: str = DEFAULT_NAME) -> tuple[Path, list[dict]]:
    """Write the overlay BOP_ROOT ``out`` (see the module docstring); returns the detections file and the
    per-instance rows of :func:`oracle_detections`. ``out`` must not exist or be empty; the source must
    not already have a segmenter ``name``."""
    from bopbench.core.errors import ConfigError, DataError
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.layouts import DETECTIONS_DIR
    from bopbench.datasets.detections import write_detections

    ds = BopDataset.open(Path(bop_root), dataset)
    if name in ds.find_segmenters():
        raise ConfigError(f"{ds.path}: segmenter {name!r} exists already; give the oracle another --name")
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise DataError(f"{out}: exists and is not empty; give a new or empty folder")
    if out.resolve() == Path(bop_root).resolve() or ds.path.resolve() in out.resolve().parents:
        raise DataError(f"{out}: inside the source dataset {ds.path}; give a folder outside it")
    dst = out / dataset
    dst.mkdir(parents=True)
    for p in sorted(ds.path.iterdir()):
        if p.name != DETECTIONS_DIR:
            _link(p, dst / p.name)
    det_dir = dst / DETECTIONS_DIR
    det_dir.mkdir()
    src_det = ds.path / DETECTIONS_DIR
    if src_det.is_dir():
        for p in sorted(src_det.iterdir()):
            _link(p, det_dir / p.name)
    dets, rows = oracle_detections(ds)
    path = write_detections(det_dir / name / f"{name}_{dataset}-{ds.split_type}.json", dets)
    return path, rows


def _summary(rows: list[dict]) -> str:
    lines = [f"{'obj':>4s} {'inst':>5s} {'visible':>8s} {'rendered/px_count_visib':>24s}"]
    by_obj: dict[int, list[dict]] = {}
    for r in rows:
        by_obj.setdefault(r["obj_id"], []).append(r)
    for o in sorted(by_obj) + ["all"]:
        rs = rows if o == "all" else by_obj[o]
        ratio = [r["px_rendered"] / r["px_count_visib"] for r in rs if r["px_count_visib"]]
        med = f"{np.median(ratio):.2f} (median)" if ratio else "-"
        lines.append(f"{o!s:>4s} {len(rs):5d} {sum(r['px_rendered'] > 0 for r in rs):8d} {med:>24s}")
    return "\n".join(lines)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bop-root", required=True, help="the source BOP_ROOT (read only)")
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True, help="the overlay BOP_ROOT to create (new or empty folder)")
    ap.add_argument("--name", default=DEFAULT_NAME, help=f"segmenter name of the oracle (default {DEFAULT_NAME})")
    a = ap.parse_args(argv)
    from bopbench.core.errors import BopbenchError

    try:
        path, rows = build_overlay(Path(a.bop_root), a.dataset, Path(a.out), a.name)
    except BopbenchError as exc:
        sys.exit(f"oracle_masks: {exc}")
    print(f"{path}: {sum(r['px_rendered'] > 0 for r in rows)} detections of {len(rows)} GT instances")
    print(_summary(rows))
    print(f"run: bopbench run --dataset {a.dataset} --bop-root {a.out} --segmentation {a.name} ...")


if __name__ == "__main__":
    main()
