import numpy as np
import pytest
from pycocotools import mask as cocomask

from bopbench.core import rle


def _random_masks(rng, n=30):
    for i in range(n):
        h, w = rng.integers(1, 60, 2)
        kind = i % 3
        if kind == 0:
            m = rng.random((h, w)) < rng.random()
        elif kind == 1:
            m = np.zeros((h, w), bool)
            m[rng.integers(0, h): rng.integers(0, h) + 5, rng.integers(0, w):] = True
        else:
            m = np.ones((h, w), bool) if i % 2 else np.zeros((h, w), bool)
        yield m


def test_roundtrip_and_pycocotools_agreement():
    rng = np.random.default_rng(0)
    for m in _random_masks(rng):
        r = rle.mask_to_rle(m)
        assert np.array_equal(rle.rle_to_mask(r), m)
        # pycocotools: uncompressed -> compressed must equal our string encoder
        coco = cocomask.frPyObjects({"counts": r["counts"], "size": r["size"]}, *r["size"])
        assert rle.rle_encode_string(r["counts"]) == coco["counts"].decode()
        enc = cocomask.encode(np.asfortranarray(m.astype(np.uint8)))
        assert enc["counts"].decode() == rle.rle_encode_string(r["counts"])
        assert rle.rle_decode_string(enc["counts"]) == r["counts"]
        assert np.array_equal(rle.rle_to_mask({"counts": enc["counts"].decode(), "size": r["size"]}), m)
        assert rle.rle_area(r) == int(m.sum()) == int(cocomask.area(enc))


def test_bbox():
    m = np.zeros((20, 30), bool)
    m[3:7, 10:25] = True
    assert rle.rle_bbox(rle.mask_to_rle(m)) == [10, 3, 15, 4] == rle.mask_bbox(m)
    assert rle.mask_bbox(np.zeros((4, 4), bool)) == [0, 0, 0, 0]


def test_bad_rle_sum():
    with pytest.raises(ValueError, match="runs sum"):
        rle.rle_to_mask({"counts": [3, 2], "size": [4, 4]})
