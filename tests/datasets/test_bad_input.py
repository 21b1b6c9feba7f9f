"""Every kind of bad BOP input raises DataError naming the file, the key/line and what was expected."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bopbench.core.errors import DataError
from bopbench.datasets import writer
from bopbench.datasets.bop import BopDataset


@pytest.fixture
def tb(tiny_bop):
    return tiny_bop


def _open(tb):
    return BopDataset.open(tb.root, tb.name)


def _edit_json(path, fn):
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def _scene(tb, scene_id=1):
    return tb.path / "test" / f"{scene_id:06d}"


def test_missing_dataset_folder(tb):
    with pytest.raises(DataError, match="dataset folder not found \\(is the dataset root right\\?.*datasets there: tiny"):
        BopDataset.open(tb.root, "lmo")


def test_missing_split(tb):
    with pytest.raises(DataError, match="test_primesense: split folder not found \\(splits in .*: test; pass split"):
        BopDataset.open(tb.root, tb.name, split="test_primesense")


def test_missing_models_info(tb):
    (tb.path / "models_eval" / "models_info.json").unlink()
    (tb.path / "models" / "models_info.json").unlink()
    with pytest.raises(DataError, match="models_info.json: file not found \\(is the dataset root right\\?\\)"):
        _open(tb).objects


def test_missing_scene_file(tb):
    (_scene(tb) / "scene_gt.json").unlink()
    with pytest.raises(DataError, match="000001/scene_gt.json: file not found \\(is the dataset root right"):
        _open(tb).gt(1, 0)


def test_missing_targets(tb):
    (tb.path / "test_targets_bop19.json").unlink()
    with pytest.raises(DataError, match="test_targets_bop19.json: file not found"):
        _open(tb).targets_bop19()


def test_malformed_json_line_col(tb):
    p = _scene(tb) / "scene_camera.json"
    lines = p.read_text().split("\n")
    lines[2] = lines[2].replace('"cam_K":', '"cam_K"', 1)  # drop a colon on line 3
    p.write_text("\n".join(lines))
    with pytest.raises(DataError, match="scene_camera.json: malformed JSON at line 3 column \\d+"):
        _open(tb).camera(1, 0)


def test_missing_key(tb):
    _edit_json(_scene(tb) / "scene_gt.json", lambda d: d["5"][0].pop("cam_t_m2c"))
    with pytest.raises(DataError, match="scene_gt.json \\[key 5/0\\]: missing key 'cam_t_m2c' \\(has: cam_R_m2c, obj_id\\)"):
        _open(tb).gt(1, 5)


def test_cam_K_wrong_shape(tb):
    _edit_json(_scene(tb) / "scene_camera.json", lambda d: d["0"]["cam_K"].pop())
    with pytest.raises(DataError, match="scene_camera.json \\[key 0/cam_K\\]: expected 9 numbers, got 8"):
        _open(tb).camera(1, 0)


def test_R_wrong_shape_and_nonnumeric(tb):
    _edit_json(_scene(tb) / "scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[1, 0, 0, 0, "a", 0, 0, 0, 1]))
    with pytest.raises(DataError, match="scene_gt.json \\[key 0/0/cam_R_m2c\\]: expected a list of 9 numbers"):
        _open(tb).gt(1, 0)


@pytest.mark.parametrize("value", [0, -0.1])
def test_bad_depth_scale(tb, value):
    _edit_json(_scene(tb) / "scene_camera.json", lambda d: d["5"].update(depth_scale=value))
    with pytest.raises(DataError, match="scene_camera.json \\[key 5/depth_scale\\]: expected > 0 \\(mm per raw depth unit\\)"):
        _open(tb).camera(1, 5)


def test_bad_camera_json_depth_scale(tb):
    _edit_json(tb.path / "camera.json", lambda d: d.update(depth_scale=0))
    with pytest.raises(DataError, match="camera.json \\[depth_scale\\]: expected > 0"):
        _open(tb).camera(1, 0)


def test_non_integer_key(tb):
    _edit_json(_scene(tb) / "scene_gt_info.json", lambda d: d.update(abc=[]))
    with pytest.raises(DataError, match="scene_gt_info.json: key 'abc' is not an integer im_id"):
        _open(tb).gt_info(1, 0)


def test_bad_models_info(tb):
    _edit_json(tb.path / "models_eval" / "models_info.json", lambda d: d["7"].pop("size_y"))
    with pytest.raises(DataError, match="models_info.json \\[key 7\\]: missing key 'size_y'"):
        _open(tb).objects
    _edit_json(tb.path / "models_eval" / "models_info.json",
               lambda d: d["1"].update(size_y=1, symmetries_discrete=[[1.0] * 12]))
    with pytest.raises(DataError, match="models_info.json \\[key 1/symmetries_discrete/0\\]: expected 16 numbers, got 12"):
        _open(tb).objects


def test_bad_targets(tb):
    _edit_json(tb.path / "test_targets_bop19.json", lambda d: d[2].pop("inst_count"))
    with pytest.raises(DataError, match="test_targets_bop19.json \\[entry 2\\]: missing key 'inst_count'"):
        _open(tb).targets_bop19()


def test_image_wrong_size(tb):
    writer.write_rgb(_scene(tb) / "rgb" / "000005.png", np.zeros((40, 64, 3), np.uint8))
    with pytest.raises(DataError, match="000005.png: image is 64x40 \\(WxH\\) but camera.json says 64x48"):
        _open(tb).rgb(1, 5)
    writer.write_depth_png(_scene(tb) / "depth" / "000005.png", np.zeros((48, 60)), 0.1)
    with pytest.raises(DataError, match="depth/000005.png: image is 60x48"):
        _open(tb).depth_mm(1, 5)


def test_missing_image_file(tb):
    (_scene(tb) / "rgb" / "000005.png").unlink()
    with pytest.raises(DataError, match="image file not found for im_id 5 \\(looked for rgb/000005"):
        _open(tb).rgb(1, 5)
    (_scene(tb) / "depth" / "000000.png").unlink()
    with pytest.raises(DataError, match="image file not found for im_id 0 \\(looked for depth/000000"):
        _open(tb).depth_mm(1, 0)


def test_corrupt_image(tb):
    (_scene(tb) / "rgb" / "000000.png").write_bytes(b"not a png")
    with pytest.raises(DataError, match="000000.png: cannot decode image"):
        _open(tb).rgb(1, 0)


def test_missing_mask(tb):
    with pytest.raises(DataError, match="mask_visib/000000_000009.png: mask file not found"):
        _open(tb).mask_visib(1, 0, 9)


def test_unknown_scene_and_image(tb):
    ds = _open(tb)
    with pytest.raises(DataError, match="000002: scene folder not found \\(scenes in .*: 1, 3\\)"):
        ds.gt(2, 0)
    with pytest.raises(DataError, match="scene_gt.json: no entry for im_id 4 \\(ids there: 0, 5\\)"):
        ds.gt(1, 4)


def test_missing_model(tb):
    (tb.path / "models" / "obj_000007.ply").unlink()
    with pytest.raises(DataError, match="obj_000007.ply: model file not found for obj_id 7"):
        _open(tb).model(7)
