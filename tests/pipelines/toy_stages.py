"""Stand-in stage functions and a hand-made mini BOP dataset for the pipeline machinery tests.

The stand-ins compute real (if crude) results from their real inputs, so cache keys, node
dependencies and outputs are exercised honestly: the target "feature" is the mean 3D point of
the masked depth, the coarse pose puts the model centroid there (shifted by 1/k mm), the
refinement scales the score by alpha, NMS keeps the best ``inst_count``.
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from bopbench.core.camera import depth_to_points
from bopbench.core.errors import DataError
from bopbench.core.mesh import Mesh, save_ply
from bopbench.core.rle import mask_to_rle, rle_to_mask
from bopbench.datasets import writer
from bopbench.datasets.detections import write_detections
from bopbench.datasets.types import CameraParams, Detection, GTInfo, GTInstance, ObjectInfo, Target
from bopbench.stages.pose_estimation import REGISTRY, FinalPoses, by_object

H, W = 48, 64
K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])


class ToyRecord:
    """A stand-in stage result: named arrays (read as attributes) with the to_arrays / from_arrays contract."""

    def __init__(self, d):
        self.d = {k: np.asarray(v) for k, v in d.items()}

    def __getattr__(self, name):
        d = self.__dict__.get("d", {})
        if name in d:
            return d[name]
        raise AttributeError(name)

    def to_arrays(self):
        return dict(self.d)

    @classmethod
    def from_arrays(cls, d):
        return cls(d)


def _sleep():
    """``TOY_SLEEP`` (s) slows each online node down."""
    s = float(os.environ.get("TOY_SLEEP", "0"))
    if s:
        time.sleep(s)


def toy_query(mesh, cfg):
    return ToyRecord({"centroid": np.asarray(mesh.vertices, float).mean(0), "n": np.array(cfg.query.n_points)})


def toy_target(depth_mm, K, candidate, cfg):
    _sleep()
    mask = rle_to_mask(candidate.mask_rle)
    pts, _ = depth_to_points(depth_mm, K, mask=mask & (depth_mm > 0))
    if len(pts) == 0:
        raise DataError(f"candidate of obj {candidate.obj_id}: no valid depth inside the mask")
    return ToyRecord({"mean": pts.mean(0), "score": np.array(candidate.score), "grid": np.array(cfg.target.grid_size)})


def toy_coarse(target_features, query, cfg):
    _sleep()
    t = target_features.mean - query.centroid + 1.0 / cfg.matching.k
    return ToyRecord({"t": t, "score": target_features.score / cfg.matching.k})


def toy_refined(matching, cfg):
    _sleep()
    return ToyRecord({"R": np.eye(3), "t": matching.t, "s_final": matching.score * cfg.refinement.alpha})


def toy_nms(candidates, refinement, cfg):
    """The best ``inst_count`` poses per object (the pipeline's grouping by object, a toy rule)."""
    _sleep()
    kept = []
    for obj_id, poses in sorted(by_object(candidates, refinement).items()):
        n = candidates.inst_count(obj_id)
        kept += [(obj_id, p) for p in sorted(poses, key=lambda r: -float(r.s_final))[: n or len(poses)]]
    return FinalPoses.of(kept)


def _toy_registry():
    reg = REGISTRY
    for name, fn, needs in (("query_caching", toy_query, ("mesh", "cfg")),
                            ("target_features", toy_target, ("depth_mm", "K", "candidate", "cfg")),
                            ("matching", toy_coarse, ("target_features", "query", "cfg")),
                            ("refinement", toy_refined, ("matching", "cfg"))):
        reg = reg.replacing(name, fn=fn, needs=needs, result=ToyRecord)
    return reg.replacing("nms", fn=toy_nms)


TOY_REGISTRY = _toy_registry()
"""The FreeZeV2 declarations with stand-in functions (same names, keys, inputs and units)."""


def _box(size: float) -> Mesh:
    c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float32) * size / 2
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], np.int32)
    return Mesh(vertices=c, faces=f, vertex_colors=None, normals=None)


def make_mini_dataset(root: Path, n_images: int = 6, name: str = "mini") -> Path:
    """Write ``root/name``: 2 box objects, 1 scene, ``n_images`` images, segmenters ``sa``, ``sb``.

    Image 0 has an all-zero depth map (every candidate fails: the image fails). Segmenter
    ``sb`` reports only image 1 (so adding it to an ensemble affects that image only).
    """
    ds = root / name
    for folder in ("models", "models_eval"):
        infos = {}
        for obj_id, size in ((1, 40.0), (2, 60.0)):
            save_ply(ds / folder / f"obj_{obj_id:06d}.ply", _box(size))
            infos[obj_id] = ObjectInfo(obj_id, float(size * np.sqrt(3)), np.full(3, -size / 2), np.full(3, size))
        writer.write_models_info(ds / folder / "models_info.json", infos)
    writer.write_camera_json(ds / "camera.json", K, W, H, 1.0)
    sc = ds / "test" / "000001"
    cams, gts, targets, dets_a, dets_b = {}, {}, [], [], []
    rng = np.random.default_rng(0)
    for im in range(n_images):
        depth = np.full((H, W), 700.0 + 10 * im, np.float32)
        if im == 0:
            depth[:] = 0
        writer.write_depth_png(sc / "depth" / f"{im:06d}.png", depth, 1.0)
        writer.write_rgb(sc / "rgb" / f"{im:06d}.png", rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
        cams[im] = CameraParams(K=K, depth_scale=1.0, width=W, height=H)
        gts[im] = [GTInstance(1, np.eye(3), np.array([0.0, 0, 700 + 10 * im]), 0),
                   GTInstance(2, np.eye(3), np.array([20.0, 0, 700 + 10 * im]), 1)]
        targets += [Target(1, im, 1, 1), Target(1, im, 2, 1)]
        for obj_id, x0 in ((1, 5), (2, 30)):
            m = np.zeros((H, W), bool)
            m[10:30, x0:x0 + 20 + im] = True
            for j in range(2):  # two masks per object
                dets_a.append(Detection(1, im, obj_id, 0.9 - 0.2 * j, (x0, 10, 20, 20), mask_to_rle(m), 0.05))
            if im == 1:
                dets_b.append(Detection(1, im, obj_id, 0.7, (x0, 12, 18, 18), mask_to_rle(np.roll(m, 2, 0)), 0.08))
    writer.write_scene_camera(sc / "scene_camera.json", cams)
    writer.write_scene_gt(sc / "scene_gt.json", gts)
    writer.write_targets(ds / "test_targets_bop19.json", targets)
    write_detections(ds / "detections" / "sa" / f"sa_{name}-test.json", dets_a)
    write_detections(ds / "detections" / "sb" / f"sb_{name}-test.json", dets_b)
    return root


def add_mini_gt(root: Path, name: str, hits: set[tuple[int, int]]) -> None:
    """GT that the stand-in stages find on the images and objects of ``hits`` (their pose puts the
    box at the mean point of its mask's depth; make_mini_dataset's masks and depth), and a
    ``scene_gt_info.json`` beside it (the split then has GT)."""
    from bopbench.datasets.bop import BopDataset

    ds = BopDataset.open(root, name)
    for sid in ds.scene_ids:
        gts = ds.scene_gt(sid)
        for (im, obj_id) in hits:
            m = np.zeros((H, W), bool)
            m[10:30, (5 if obj_id == 1 else 30):(25 if obj_id == 1 else 50) + im] = True
            pts, _ = depth_to_points(np.full((H, W), 700.0 + 10 * im), K, mask=m)
            gts[im] = [GTInstance(g.obj_id, g.R, pts.mean(0) if g.obj_id == obj_id else g.t, g.inst_idx)
                       for g in gts[im]]
        writer.write_scene_gt(ds.gt_file(sid), gts)
        infos = {im: [GTInfo((0, 0, 10, 10), (0, 0, 10, 10), 100, 100, 100, 1.0) for _ in insts]
                 for im, insts in gts.items()}
        writer.write_scene_gt_info(ds.scene_path(sid) / "scene_gt_info.json", infos)
