"""writer.py: BOP layout, deterministic bytes, and write -> read -> write identity."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from bopbench.core.errors import DataError
from bopbench.datasets import writer
from bopbench.datasets.bop import (BopDataset, parse_models_info, parse_scene_camera, parse_scene_gt,
                                   parse_scene_gt_info, parse_targets)


def _tree_bytes(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_data_writes_same_bytes(tmp_path, make_tiny_bop):
    a = make_tiny_bop(tmp_path / "a", seed=3)
    b = make_tiny_bop(tmp_path / "b", seed=3)
    ta, tb = _tree_bytes(a.path), _tree_bytes(b.path)
    assert ta.keys() == tb.keys() and len(ta) > 20
    assert ta == tb
    c = make_tiny_bop(tmp_path / "c", seed=4)
    assert _tree_bytes(c.path)["test/000001/scene_gt.json"] != ta["test/000001/scene_gt.json"]


def test_json_layout_as_bop(tiny_bop):
    sp = tiny_bop.path / "test" / "000001"
    text = (sp / "scene_gt.json").read_text()
    lines = text.split("\n")
    assert lines[0] == "{" and lines[-1] == "}"
    assert [ln.split(":")[0].strip() for ln in lines[1:-1]] == ['"0"', '"5"']  # one image per line, sorted
    gt = json.loads(text)
    inst = gt["5"][0]
    assert sorted(inst) == ["cam_R_m2c", "cam_t_m2c", "obj_id"]
    assert len(inst["cam_R_m2c"]) == 9 and len(inst["cam_t_m2c"]) == 3 and isinstance(inst["obj_id"], int)
    cam = json.loads((sp / "scene_camera.json").read_text())
    assert sorted(cam["0"]) == ["cam_K", "depth_scale"]
    assert sorted(cam["5"]) == ["cam_K", "cam_R_w2c", "cam_t_w2c", "depth_scale"]
    K = np.array(cam["0"]["cam_K"]).reshape(3, 3)
    np.testing.assert_array_equal(K, tiny_bop.cameras[1][0].K)  # row-major
    info = json.loads((sp / "scene_gt_info.json").read_text())["0"][0]
    assert sorted(info) == ["bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib",
                            "visib_fract"]
    mi = json.loads((tiny_bop.path / "models" / "models_info.json").read_text())
    assert sorted(mi) == ["1", "7"]
    assert len(mi["1"]["symmetries_discrete"][0]) == 16 and "symmetries_continuous" not in mi["1"]
    assert mi["7"]["symmetries_continuous"] == [{"axis": [0.0, 0.0, 1.0], "offset": [0.0, 0.0, 0.0]}]
    cj = json.loads((tiny_bop.path / "camera.json").read_text())
    assert cj == {"cx": 31.5, "cy": 23.25, "depth_scale": 0.1, "fx": 60.0, "fy": 61.0, "height": 48, "width": 64}
    t19 = json.loads((tiny_bop.path / "test_targets_bop19.json").read_text())
    assert sorted(t19[0]) == ["im_id", "inst_count", "obj_id", "scene_id"]
    t24 = json.loads((tiny_bop.path / "test_targets_bop24.json").read_text())
    assert sorted(t24[0]) == ["im_id", "scene_id"]


@pytest.mark.parametrize("fname,parse,write", [
    ("scene_gt.json", parse_scene_gt, writer.write_scene_gt),
    ("scene_gt_info.json", parse_scene_gt_info, writer.write_scene_gt_info),
    ("scene_camera.json", parse_scene_camera, writer.write_scene_camera),
])
def test_scene_files_read_write_identity(tiny_bop, tmp_path, fname, parse, write):
    src = tiny_bop.path / "test" / "000001" / fname
    out = write(tmp_path / fname, parse(src))
    assert out.read_bytes() == src.read_bytes()


def test_models_info_and_targets_identity(tiny_bop, tmp_path):
    src = tiny_bop.path / "models_eval" / "models_info.json"
    assert writer.write_models_info(tmp_path / "mi.json", parse_models_info(src)).read_bytes() == src.read_bytes()
    for name, bop24 in (("test_targets_bop19.json", False), ("test_targets_bop24.json", True)):
        src = tiny_bop.path / name
        out = writer.write_targets(tmp_path / name, parse_targets(src, bop24=bop24))
        assert out.read_bytes() == src.read_bytes()


def test_float_precision_survives(tmp_path):
    from bopbench.datasets.types import GTInstance

    rng = np.random.default_rng(1)
    R, t = rng.normal(size=(3, 3)), rng.normal(size=3) * 1e3
    p = writer.write_scene_gt(tmp_path / "g.json", {0: [GTInstance(2, R, t, 0)]})
    g = parse_scene_gt(p)[0][0]
    np.testing.assert_array_equal(g.R, R)  # shortest round-trip repr: exact
    np.testing.assert_array_equal(g.t, t)


class TestImages:
    def test_depth_png_uint16(self, tmp_path):
        depth = np.array([[0.0, 100.04, 100.06], [6553.5, 1.0, 0.04]], np.float32)
        p = writer.write_depth_png(tmp_path / "d.png", depth, 0.1)
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        np.testing.assert_array_equal(raw, [[0, 1000, 1001], [65535, 10, 0]])

    def test_depth_overflow_and_bad_values(self, tmp_path):
        with pytest.raises(DataError, match="overflows 16 bits.*larger depth_scale"):
            writer.write_depth_png(tmp_path / "d.png", np.full((2, 2), 7000.0), 0.1)
        with pytest.raises(DataError, match="NaN/Inf"):
            writer.write_depth_png(tmp_path / "d.png", np.array([[np.nan, 1.0]]), 0.1)
        with pytest.raises(DataError, match="negative"):
            writer.write_depth_png(tmp_path / "d.png", np.array([[-1.0, 1.0]]), 0.1)
        with pytest.raises(DataError, match="depth_scale must be > 0"):
            writer.write_depth_png(tmp_path / "d.png", np.ones((2, 2)), 0.0)

    def test_mask_0_255(self, tmp_path):
        m = np.zeros((5, 6), bool)
        m[1:3, 2:5] = True
        raw = cv2.imread(str(writer.write_mask_png(tmp_path / "m.png", m)), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint8 and set(np.unique(raw)) == {0, 255}
        np.testing.assert_array_equal(raw == 255, m)

    def test_rgb_channel_order(self, tmp_path):
        img = np.zeros((4, 5, 3), np.uint8)
        img[..., 0] = 255  # red
        p = writer.write_rgb(tmp_path / "c.png", img)
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        assert (bgr[..., 2] == 255).all() and (bgr[..., :2] == 0).all()

    def test_rgb_bad_input(self, tmp_path):
        with pytest.raises(DataError, match="must be uint8"):
            writer.write_rgb(tmp_path / "c.png", np.zeros((4, 5, 3), np.float32))
        with pytest.raises(DataError, match="unsupported image extension '.bmp'"):
            writer.write_rgb(tmp_path / "c.bmp", np.zeros((4, 5, 3), np.uint8))


def test_writer_rejects_bad_records(tmp_path):
    from bopbench.datasets.types import CameraParams, Target

    with pytest.raises(DataError, match="cam_K: expected 9 numbers, got 8"):
        writer.write_scene_camera(tmp_path / "c.json", {0: CameraParams(np.ones(8), 1.0)})
    with pytest.raises(DataError, match="depth_scale must be > 0"):
        writer.write_scene_camera(tmp_path / "c.json", {0: CameraParams(np.eye(3), -1.0)})
    with pytest.raises(DataError, match="inst_count but no obj_id"):
        writer.write_targets(tmp_path / "t.json", [Target(1, 2, None, 3)])


def test_dataset_written_by_writer_opens(tiny_bop):
    ds = BopDataset.open(tiny_bop.root, tiny_bop.name)
    assert sum(len(ds.image_ids(s)) for s in ds.scene_ids) == 3


@pytest.mark.toolkit
def test_official_toolkit_reads_what_we_write(tiny_bop, tmp_path):
    """The BOP toolkit's own loaders (bop_toolkit_lib/inout.py) read our files to the same values."""
    import os
    import sys

    tk = os.environ.get("BOP_TOOLKIT_DIR")
    if not tk:
        pytest.skip("set BOP_TOOLKIT_DIR to a bop_toolkit checkout to run this check")
    sys.path.insert(0, tk)
    try:
        from bop_toolkit_lib import inout
    finally:
        sys.path.remove(tk)
    from bopbench.datasets.results import write_results_csv
    from bopbench.datasets.types import Estimate

    sp = tiny_bop.path / "test" / "000001"
    gt = inout.load_scene_gt(sp / "scene_gt.json")
    for im_id, insts in tiny_bop.gt[1].items():
        assert [g["obj_id"] for g in gt[im_id]] == [g.obj_id for g in insts]
        for a, b in zip(gt[im_id], insts):
            np.testing.assert_array_equal(a["cam_R_m2c"], b.R)
            np.testing.assert_array_equal(a["cam_t_m2c"].ravel(), b.t)
    cams = inout.load_scene_camera(sp / "scene_camera.json")
    np.testing.assert_array_equal(cams[5]["cam_K"], tiny_bop.cameras[1][5].K)
    np.testing.assert_array_equal(cams[5]["cam_R_w2c"], tiny_bop.cameras[1][5].R_w2c)
    cam = inout.load_cam_params(tiny_bop.path / "camera.json")
    assert cam["im_size"] == (64, 48) and cam["depth_scale"] == 0.1
    depth = inout.load_depth(sp / "depth" / "000000.png") * cam["depth_scale"]
    assert np.abs(depth - tiny_bop.depth_mm[(1, 0)]).max() <= 0.05 + 1e-4
    np.testing.assert_array_equal(inout.load_im(sp / "rgb" / "000000.png"), tiny_bop.rgb[(1, 0)])
    info = inout.load_json(tiny_bop.path / "models_eval" / "models_info.json", keys_to_int=True)
    assert info[7]["diameter"] == tiny_bop.objects[7].diameter
    assert info[1]["symmetries_discrete"][0] == tiny_bop.objects[1].symmetries_discrete[0].ravel().tolist()
    est = [Estimate(1, 0, 1, 0.5, np.eye(3), np.array([1.0, 2.0, 3.0]), 0.25)]
    res = inout.load_bop_results(write_results_csv(tmp_path / "m_tiny-test.csv", est))
    assert res[0]["obj_id"] == 1 and res[0]["time"] == 0.25
    np.testing.assert_array_equal(res[0]["t"].ravel(), [1.0, 2.0, 3.0])
    # the toolkit's own writer produces byte-identical files from what it loaded
    inout.save_scene_gt(tmp_path / "gt.json", inout.load_scene_gt(sp / "scene_gt.json"))
    assert (tmp_path / "gt.json").read_bytes() == (sp / "scene_gt.json").read_bytes()
    inout.save_scene_camera(tmp_path / "cam.json", inout.load_scene_camera(sp / "scene_camera.json"))
    assert (tmp_path / "cam.json").read_bytes() == (sp / "scene_camera.json").read_bytes()
    inout.save_json(tmp_path / "t.json", inout.load_json(tiny_bop.path / "test_targets_bop19.json"))
    assert (tmp_path / "t.json").read_bytes() == (tiny_bop.path / "test_targets_bop19.json").read_bytes()
