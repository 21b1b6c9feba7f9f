"""Fixtures: a tiny BOP dataset (64x48 images) written to tmp_path with bopbench's writer.

The fixture returns the exact records it wrote, so reader tests compare what comes back with
what went in (no hard-coded expectations).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from bopbench.core.mesh import Mesh, save_ply
from bopbench.core.transforms import random_rotation
from bopbench.datasets import writer
from bopbench.datasets.bop import image_path, mask_path, model_path, scene_dir
from bopbench.datasets.types import CameraParams, GTInfo, GTInstance, ObjectInfo, Target

W, H = 64, 48
DEPTH_SCALE = 0.1


def cube_mesh(size: float, color: tuple[int, int, int]) -> Mesh:
    s = size / 2
    v = np.array([[x, y, z] for x in (-s, s) for y in (-s, s) for z in (-s, s)], dtype=np.float32)
    f = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]], dtype=np.int32)
    c = np.tile(np.array(color, dtype=np.uint8), (len(v), 1))
    return Mesh(v, f, c, None)


@dataclass
class TinyBop:
    root: Path
    name: str
    split: str
    objects: dict[int, ObjectInfo]
    meshes: dict[int, Mesh]
    cameras: dict[int, dict[int, CameraParams]]
    gt: dict[int, dict[int, list[GTInstance]]]
    gt_info: dict[int, dict[int, list[GTInfo]]]
    rgb: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    depth_mm: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    masks: dict[tuple[int, int, int], np.ndarray] = field(default_factory=dict)
    masks_visib: dict[tuple[int, int, int], np.ndarray] = field(default_factory=dict)
    targets19: list[Target] = field(default_factory=list)
    targets24: list[Target] = field(default_factory=list)

    @property
    def path(self) -> Path:
        return self.root / self.name


def build_tiny_bop(root: Path, name: str = "tiny", split: str = "test", gray: bool = False,
                   seed: int = 0) -> TinyBop:
    """Write a 2-object, 2-scene dataset (scene 1: 2 images, scene 3: 1 image) under root/name."""
    rng = np.random.default_rng(seed)
    path = root / name
    K = np.array([[60.0, 0.0, 31.5], [0.0, 61.0, 23.25], [0.0, 0.0, 1.0]])
    sym_z180 = np.diag([-1.0, -1.0, 1.0, 1.0])
    sym_z180[:3, 3] = [0.0, 0.0, 1.5]
    objects = {
        1: ObjectInfo(1, 34.64, np.array([-10.0, -10.0, -10.0]), np.array([20.0, 20.0, 20.0]),
                      (sym_z180,), ()),
        7: ObjectInfo(7, 51.96152422706632, np.array([-15.0, -15.0, -15.0]), np.array([30.0, 30.0, 30.0]),
                      (), ({"axis": np.array([0.0, 0.0, 1.0]), "offset": np.array([0.0, 0.0, 0.0])},)),
    }
    meshes = {1: cube_mesh(20.0, (200, 30, 30)), 7: cube_mesh(30.0, (30, 200, 30))}
    for folder in ("models", "models_eval"):
        writer.write_models_info(path / folder / "models_info.json", objects)
        for oid, m in meshes.items():
            save_ply(model_path(path / folder, oid), m)
    writer.write_camera_json(path / "camera.json", K, W, H, DEPTH_SCALE)

    tb = TinyBop(root, name, split, objects, meshes, {}, {}, {})
    layout = {1: [0, 5], 3: [2]}
    for scene_id, im_ids in layout.items():
        sp = scene_dir(path / split, scene_id)
        cams, gts, infos = {}, {}, {}
        for im_id in im_ids:
            Rw = random_rotation(rng) if im_id == 5 else None
            tw = rng.uniform(-100, 100, 3) if im_id == 5 else None
            cams[im_id] = CameraParams(K, DEPTH_SCALE, Rw, tw, W, H)
            insts = [GTInstance(oid, random_rotation(rng), rng.uniform(-50, 50, 3) + [0, 0, 600], k)
                     for k, oid in enumerate([1, 7, 7][: 1 + (im_id + scene_id) % 3])]
            gts[im_id] = insts
            ii = []
            for k, g in enumerate(insts):
                m = np.zeros((H, W), bool)
                x0, y0 = 4 + 10 * k, 3 + 8 * k
                m[y0:y0 + 20, x0:x0 + 25] = True
                mv = m.copy()
                mv[y0:y0 + 5, :] = False
                tb.masks[(scene_id, im_id, k)] = m
                tb.masks_visib[(scene_id, im_id, k)] = mv
                writer.write_mask_png(mask_path(sp, im_id, k), m)
                writer.write_mask_png(mask_path(sp, im_id, k, visib=True), mv)
                ii.append(GTInfo((x0, y0, 25, 20), (x0, y0 + 5, 25, 15), int(m.sum()), int(m.sum()) - 3,
                                 int(mv.sum()), float(mv.sum() / m.sum())))
            infos[im_id] = ii
            img = rng.integers(0, 256, (H, W) if gray else (H, W, 3), dtype=np.uint8)
            if gray:
                writer.write_rgb(image_path(sp, "gray", im_id, ".tif"), img)
            else:
                writer.write_rgb(image_path(sp, "rgb", im_id, ".png"), img)
            depth = np.round(rng.uniform(300, 900, (H, W)), 1).astype(np.float32)
            depth[:5, :7] = 0.0  # holes
            writer.write_depth_png(image_path(sp, "depth", im_id), depth, DEPTH_SCALE)
            tb.rgb[(scene_id, im_id)] = img
            tb.depth_mm[(scene_id, im_id)] = depth
            for oid in sorted({g.obj_id for g in insts}):
                tb.targets19.append(Target(scene_id, im_id, oid, sum(g.obj_id == oid for g in insts)))
            tb.targets24.append(Target(scene_id, im_id))
        writer.write_scene_camera(sp / "scene_camera.json", cams)
        writer.write_scene_gt(sp / "scene_gt.json", gts)
        writer.write_scene_gt_info(sp / "scene_gt_info.json", infos)
        tb.cameras[scene_id], tb.gt[scene_id], tb.gt_info[scene_id] = cams, gts, infos
    writer.write_targets(path / "test_targets_bop19.json", tb.targets19)
    writer.write_targets(path / "test_targets_bop24.json", tb.targets24)
    return tb


@pytest.fixture
def tiny_bop(tmp_path) -> TinyBop:
    return build_tiny_bop(tmp_path / "bop")


@pytest.fixture
def make_tiny_bop():
    """The builder itself, for tests that need a variant (name, split, gray images)."""
    return build_tiny_bop
