"""BOP default-detections JSON: round trips (list and compressed counts), validation messages."""
from __future__ import annotations

import json

import numpy as np
import pytest

from bopbench.core.errors import DataError
from bopbench.core.rle import mask_to_rle, rle_encode_string, rle_to_mask
from bopbench.datasets.detections import read_detections, write_detections
from bopbench.datasets.types import Detection


def _masks(n=4, h=48, w=64, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        m = np.zeros((h, w), bool)
        x, y = rng.integers(0, w - 10), rng.integers(0, h - 10)
        m[y:y + rng.integers(3, 10), x:x + rng.integers(3, 10)] = True
        out.append(m)
    return out


def _dets(compressed: bool):
    dets = []
    for i, m in enumerate(_masks()):
        rle = mask_to_rle(m)
        if compressed:
            rle = {"counts": rle_encode_string(rle["counts"]), "size": rle["size"]}
        ys, xs = np.nonzero(m)
        bbox = (int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1))
        dets.append(Detection(scene_id=1, image_id=i // 2, category_id=1 + i % 3, score=0.9 - 0.1 * i,
                              bbox=bbox, segmentation=rle, time=0.125 * (i // 2)))
    return dets


@pytest.mark.parametrize("compressed", [False, True])
def test_round_trip(tmp_path, compressed):
    dets = _dets(compressed)
    p = write_detections(tmp_path / "d.json", dets)
    got = read_detections(p)
    assert got == dets  # dataclass equality incl. RLE kept as given (list stays list, str stays str)
    for d, m in zip(got, _masks()):
        assert isinstance(d.segmentation["counts"], str if compressed else list)
        np.testing.assert_array_equal(rle_to_mask(d.segmentation), m)
    # rewrite is byte-identical
    assert write_detections(tmp_path / "e.json", got).read_bytes() == p.read_bytes()


def test_bop_layout(tmp_path):
    p = write_detections(tmp_path / "d.json", _dets(False))
    raw = json.loads(p.read_text())
    assert isinstance(raw, list) and len(raw) == 4
    assert sorted(raw[0]) == ["bbox", "category_id", "image_id", "scene_id", "score", "segmentation", "time"]
    assert sorted(raw[0]["segmentation"]) == ["counts", "size"] and raw[0]["segmentation"]["size"] == [48, 64]


def test_missing_time_is_unknown(tmp_path):
    d = json.loads(write_detections(tmp_path / "d.json", _dets(False)).read_text())
    del d[0]["time"]
    (tmp_path / "d.json").write_text(json.dumps(d))
    assert read_detections(tmp_path / "d.json")[0].time == -1.0


def test_pycocotools_agrees_on_compressed(tmp_path):
    mask_util = pytest.importorskip("pycocotools.mask")
    for d, m in zip(read_detections(write_detections(tmp_path / "d.json", _dets(True))), _masks()):
        rle = {"counts": d.segmentation["counts"].encode(), "size": d.segmentation["size"]}
        np.testing.assert_array_equal(mask_util.decode(rle).astype(bool), m)


def _entry():
    return {"scene_id": 1, "image_id": 2, "category_id": 3, "score": 0.5, "bbox": [1, 2, 3, 4],
            "segmentation": {"counts": [2, 3, 7], "size": [3, 4]}, "time": 0.1}


@pytest.mark.parametrize("mutate,msg", [
    (lambda e: e.pop("score"), "entry 1: missing key 'score'"),
    (lambda e: e.update(bbox=[1, 2, 3]), "entry 1 \\[bbox\\]: expected \\[x, y, w, h\\] \\(4 numbers\\)"),
    (lambda e: e.update(bbox=[1, 2, -3, 4]), "entry 1 \\[bbox\\]: width and height must be >= 0"),
    (lambda e: e.update(image_id="2"), "entry 1 \\[image_id\\]: expected an integer"),
    (lambda e: e.update(category_id=1.5), "entry 1 \\[category_id\\]: expected an integer"),
    (lambda e: e.update(score=None), "entry 1 \\[score\\]: expected a finite number"),
    (lambda e: e.update(time="fast"), "entry 1 \\[time\\]: expected a finite number"),
    (lambda e: e.update(segmentation={"counts": [1, 2]}), "entry 1 \\[segmentation\\]: missing key\\(s\\) size"),
    (lambda e: e.update(segmentation={"counts": [1, 2], "size": [3, 4]}),
     "entry 1 \\[segmentation.counts\\]: run lengths sum to 3, expected H\\*W = 3\\*4 = 12"),
    (lambda e: e.update(segmentation={"counts": [12, -1, 1], "size": [3, 4]}),
     "entry 1 \\[segmentation.counts\\]: expected non-negative integer run lengths"),
    (lambda e: e.update(segmentation={"counts": 5, "size": [3, 4]}),
     "entry 1 \\[segmentation.counts\\]: expected a list of ints or a COCO RLE string"),
    (lambda e: e.update(segmentation={"counts": [12], "size": [3]}), "entry 1 \\[segmentation.size\\]: expected \\[H, W\\]"),
])
def test_bad_entries(tmp_path, mutate, msg):
    bad = _entry()
    mutate(bad)
    p = tmp_path / "dets.json"
    p.write_text(json.dumps([_entry(), bad]))
    with pytest.raises(DataError, match=msg) as ei:
        read_detections(p)
    assert str(p) in str(ei.value)


def test_not_a_list_and_missing_file(tmp_path):
    p = tmp_path / "dets.json"
    p.write_text(json.dumps({"a": 1}))
    with pytest.raises(DataError, match="expected a JSON list of detections, got dict"):
        read_detections(p)
    with pytest.raises(DataError, match="nope.json: file not found"):
        read_detections(tmp_path / "nope.json")
