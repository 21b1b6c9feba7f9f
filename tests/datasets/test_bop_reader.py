"""BopDataset reads back exactly what the writer wrote (tiny dataset from conftest)."""
from __future__ import annotations

import numpy as np
import pytest

from bopbench.core.errors import DataError
from bopbench.datasets.bop import DATASET_SPLITS, BopDataset, split_type

W, H, DEPTH_SCALE = 64, 48, 0.1  # as written by conftest.build_tiny_bop


@pytest.fixture
def ds(tiny_bop):
    return BopDataset.open(tiny_bop.root, tiny_bop.name)


class TestOpen:
    def test_attributes(self, tiny_bop, ds):
        assert ds.name == "tiny" and ds.split == "test"
        assert ds.path == tiny_bop.path and ds.split_dir == tiny_bop.path / "test"
        assert ds.scene_ids == sorted(tiny_bop.gt)
        assert ds.obj_ids == sorted(tiny_bop.objects)
        assert ds.image_ids(1) == [0, 5] and ds.image_ids(3) == [2]

    def test_default_splits(self):
        assert DATASET_SPLITS["tless"] == "test_primesense" and DATASET_SPLITS["hb"] == "test_primesense"
        assert all(DATASET_SPLITS[n] == "test" for n in ("lmo", "tudl", "icbin", "itodd", "ycbv", "synth"))
        assert split_type("test_primesense") == "test"

    def test_default_split_from_table_and_override(self, tmp_path, make_tiny_bop):
        tb = make_tiny_bop(tmp_path, name="tless", split="test_primesense")
        ds = BopDataset.open(tmp_path, "tless")
        assert ds.split == "test_primesense" and ds.split_type == "test"
        assert ds.scene_ids == sorted(tb.gt)
        with pytest.raises(DataError, match="split folder not found.*test_primesense"):
            BopDataset.open(tmp_path, "tless", split="test")

    def test_sensor_camera_file(self, tmp_path, make_tiny_bop):
        tb = make_tiny_bop(tmp_path, name="hb", split="test_primesense")
        # per-sensor camera file wins over camera.json
        (tb.path / "camera.json").rename(tb.path / "camera_primesense.json")
        ds = BopDataset.open(tmp_path, "hb")
        assert ds.camera_json_path.name == "camera_primesense.json"
        assert (ds.camera(1, 0).width, ds.camera(1, 0).height) == (W, H)


class TestRecords:
    def test_objects(self, tiny_bop, ds):
        for oid, ref in tiny_bop.objects.items():
            got = ds.objects[oid]
            assert got.obj_id == oid and got.diameter == ref.diameter
            np.testing.assert_array_equal(got.min_xyz, ref.min_xyz)
            np.testing.assert_array_equal(got.size_xyz, ref.size_xyz)
            assert len(got.symmetries_discrete) == len(ref.symmetries_discrete)
            for a, b in zip(got.symmetries_discrete, ref.symmetries_discrete):
                assert a.shape == (4, 4)
                np.testing.assert_array_equal(a, b)
            assert len(got.symmetries_continuous) == len(ref.symmetries_continuous)
            for a, b in zip(got.symmetries_continuous, ref.symmetries_continuous):
                np.testing.assert_array_equal(a["axis"], b["axis"])
                np.testing.assert_array_equal(a["offset"], b["offset"])
        assert sorted(ds.models_info) == sorted(tiny_bop.objects)

    def test_cameras(self, tiny_bop, ds):
        for scene_id, cams in tiny_bop.cameras.items():
            for im_id, ref in cams.items():
                got = ds.camera(scene_id, im_id)
                np.testing.assert_array_equal(got.K, ref.K)
                assert got.depth_scale == ref.depth_scale
                assert (got.width, got.height) == (W, H)
                if ref.R_w2c is None:
                    assert got.R_w2c is None and got.t_w2c is None
                else:
                    np.testing.assert_array_equal(got.R_w2c, ref.R_w2c)
                    np.testing.assert_array_equal(got.t_w2c, ref.t_w2c)

    def test_gt_and_gt_info(self, tiny_bop, ds):
        n = 0
        for scene_id, gts in tiny_bop.gt.items():
            for im_id, ref in gts.items():
                got = ds.gt(scene_id, im_id)
                assert [g.obj_id for g in got] == [g.obj_id for g in ref]
                assert [g.inst_idx for g in got] == list(range(len(ref)))
                for a, b in zip(got, ref):
                    np.testing.assert_array_equal(a.R, b.R)
                    np.testing.assert_array_equal(a.t, b.t)
                    assert a.R.shape == (3, 3) and a.t.shape == (3,)
                assert ds.gt_info(scene_id, im_id) == tiny_bop.gt_info[scene_id][im_id]
                n += len(got)
        assert n >= 4

    def test_targets(self, tiny_bop, ds):
        assert ds.targets_bop19() == tiny_bop.targets19
        assert ds.targets_bop24() == tiny_bop.targets24
        assert all(t.obj_id is None and t.inst_count is None for t in ds.targets_bop24())

    def test_json_parsed_once_per_scene(self, tiny_bop, ds):
        ds.gt(1, 0)
        (tiny_bop.path / "test" / "000001" / "scene_gt.json").write_text("not json")
        got = ds.gt(1, 5)  # from the per-scene cache: the broken file is not re-read
        assert [g.obj_id for g in got] == [g.obj_id for g in tiny_bop.gt[1][5]]
        for a, b in zip(got, tiny_bop.gt[1][5], strict=True):
            np.testing.assert_allclose(a.R, b.R, atol=1e-6)
            np.testing.assert_allclose(a.t, b.t, atol=1e-6)
        fresh = BopDataset.open(tiny_bop.root, tiny_bop.name)
        with pytest.raises(DataError, match="malformed JSON"):
            fresh.gt(1, 0)


class TestImages:
    def test_rgb_depth_masks(self, tiny_bop, ds):
        for (scene_id, im_id), ref in tiny_bop.rgb.items():
            rgb = ds.rgb(scene_id, im_id)
            assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
            np.testing.assert_array_equal(rgb, ref)
            depth = ds.depth_mm(scene_id, im_id)
            assert depth.dtype == np.float32 and depth.shape == (H, W)
            ref_d = tiny_bop.depth_mm[(scene_id, im_id)]
            # 16-bit quantisation at depth_scale: error at most half a raw unit
            assert np.abs(depth - ref_d).max() <= DEPTH_SCALE / 2 + 1e-4
            assert np.all(depth[ref_d == 0] == 0) and np.all(depth[ref_d > 0] > 0)
        for (scene_id, im_id, k), ref in tiny_bop.masks.items():
            m = ds.mask(scene_id, im_id, k)
            assert m.dtype == bool
            np.testing.assert_array_equal(m, ref)
            np.testing.assert_array_equal(ds.mask_visib(scene_id, im_id, k),
                                          tiny_bop.masks_visib[(scene_id, im_id, k)])

    def test_gray_dataset_tif(self, tmp_path, make_tiny_bop):
        tb = make_tiny_bop(tmp_path, name="itodd", gray=True)
        ds = BopDataset.open(tmp_path, "itodd")
        assert ds.is_gray and ds.image_file(1, 0).parent.name == "gray"
        ref = tb.rgb[(1, 0)]
        np.testing.assert_array_equal(ds.image(1, 0), ref)
        rgb = ds.rgb(1, 0)
        assert rgb.shape == (H, W, 3)
        for c in range(3):
            np.testing.assert_array_equal(rgb[:, :, c], ref)

    def test_jpg_images(self, tiny_bop, ds):
        from bopbench.datasets.writer import write_rgb

        p = tiny_bop.path / "test" / "000003" / "rgb"
        img = np.zeros((H, W, 3), np.uint8)
        img[:, :, 0] = 200  # flat red: survives JPEG almost exactly
        (p / "000002.png").unlink()
        write_rgb(p / "000002.jpg", img)
        got = ds.rgb(3, 2)
        assert got.shape == (H, W, 3)
        assert np.abs(got.astype(int) - img).max() <= 3

    def test_models(self, tiny_bop, ds):
        for oid, ref in tiny_bop.meshes.items():
            for m in (ds.model(oid), ds.model_eval(oid)):
                np.testing.assert_allclose(m.vertices, ref.vertices)
                np.testing.assert_array_equal(m.faces, ref.faces)
                np.testing.assert_array_equal(m.vertex_colors, ref.vertex_colors)
        assert ds.model(1) is ds.model(1)  # cached per dataset object


class TestDefaultDetections:
    def test_finds_bop_named_file(self, tiny_bop, ds):
        d = tiny_bop.path / "detections" / "cnos-fastsam"
        d.mkdir(parents=True)
        f = d / "cnos-fastsam_tiny-test_abc123.json"
        f.write_text("[]")
        assert ds.default_detections("cnos-fastsam") == f

    def test_missing(self, ds):
        with pytest.raises(DataError, match="no detections file 'oracle_tiny-test\\*.json'"):
            ds.default_detections("oracle")


class TestInfo:
    def test_summary_counts(self, tiny_bop, ds):
        from bopbench.datasets.info import dataset_summary, format_summary

        s = dataset_summary(ds)
        per_image = [len(v) for sc in tiny_bop.gt.values() for v in sc.values()]
        assert s["n_scenes"] == 2 and s["n_images"] == len(per_image)
        assert s["n_targets_bop19"] == len(tiny_bop.targets19) and s["n_targets_bop24"] == len(tiny_bop.targets24)
        assert s["n_instances"] == sum(per_image)
        assert s["instances_per_image"] == {"min": min(per_image), "mean": np.mean(per_image), "max": max(per_image)}
        assert [(o["obj_id"], o["symmetry"]) for o in s["objects"]] == [(1, "discrete"), (7, "continuous")]
        vf = [i.visib_fract for sc in tiny_bop.gt_info.values() for v in sc.values() for i in v]
        counts = s["visib_hist"]["counts"]
        assert len(counts) == 10 and sum(counts) == len(vf)
        assert counts[int(vf[0] * 10)] == sum(1 for v in vf if int(v * 10) == int(vf[0] * 10))
        text = format_summary(s)
        assert "scenes 2" in text and "targets bop19 5" in text and "51.96" in text
        import re

        hist_lines = [ln for ln in text.splitlines() if re.match(r"\s+\d\.\d-\d\.\d\s+\d+", ln)]
        assert len(hist_lines) == 10
        assert [int(ln.split()[1]) for ln in hist_lines] == counts
        assert any(re.match(r"\s+7\s+51\.96\s+continuous$", ln) for ln in text.splitlines())

    def test_summary_without_gt(self, tiny_bop, ds):
        from bopbench.datasets.info import dataset_summary, format_summary

        for sid in (1, 3):
            (tiny_bop.path / "test" / f"{sid:06d}" / "scene_gt.json").unlink()
            (tiny_bop.path / "test" / f"{sid:06d}" / "scene_gt_info.json").unlink()
        (tiny_bop.path / "test_targets_bop24.json").unlink()
        s = dataset_summary(ds)
        assert s["n_instances"] is None and s["visib_hist"] is None and s["n_targets_bop24"] is None
        assert "bop24 -" in format_summary(s)


def test_pickles_without_caches(tiny_bop, ds):
    import pickle

    ds.gt(1, 0)
    ds2 = pickle.loads(pickle.dumps(ds))
    assert (ds2.path, ds2.split) == (ds.path, ds.split) and ds2._scene_cache == {}
    assert ds2.gt(1, 0)[0].obj_id == ds.gt(1, 0)[0].obj_id
