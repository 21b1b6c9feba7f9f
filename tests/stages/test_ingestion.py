"""Segmentation ingestion: top-M per segmenter, union, detection threshold, ties, times."""
from __future__ import annotations

import numpy as np
import pytest

from bopbench.core.errors import ConfigError, DataError
from bopbench.datasets.types import Detection, Target
from bopbench.stages.config import IngestionConfig
from bopbench.stages.segmentation_ingestion import (
    ImageCandidates,
    candidate_masks,
    candidates_from_arrays,
    candidates_to_arrays,
    masks_per_segmenter,
)


def det(obj, score, im=0, scene=1, time=0.5, counts=None):
    return Detection(scene_id=scene, image_id=im, category_id=obj, score=score, bbox=(1, 2, 3, 4),
                     segmentation={"counts": counts if counts is not None else [0, 3, 5], "size": [2, 4]}, time=time)


def ids(cands, seg=None):
    return [(c.obj_id, c.det_index) for c in cands if seg is None or c.segmenter == seg]


class TestLocalization:
    def test_top_m_per_segmenter_and_union(self):
        a = [det(1, s) for s in (0.1, 0.9, 0.5, 0.7, 0.3)] + [det(2, 0.8), det(2, 0.2), det(3, 0.99)]
        b = [det(1, 0.2, time=0.25), det(1, 0.6, time=0.25), det(1, 0.4, time=0.25)]
        targets = [Target(1, 0, 1, 2), Target(1, 0, 2, 1)]
        out = candidate_masks({"b": b, "a": a}, targets, IngestionConfig(), "localization")
        ic = out[(1, 0)]
        # obj 1: N=2 -> M=3 per segmenter: a's 0.9, 0.7, 0.5 and b's 0.6, 0.4, 0.2; obj 2: M=2 from a only
        assert ids(ic.candidates, "a") == [(1, 1), (1, 3), (1, 2), (2, 5), (2, 6)]
        assert ids(ic.candidates, "b") == [(1, 1), (1, 2), (1, 0)]
        assert [c.segmenter for c in ic.for_object(1)] == ["a"] * 3 + ["b"] * 3  # union, no merging
        assert 3 not in [c.obj_id for c in ic.candidates]  # not a target
        assert ic.inst_count(1) == 2 and ic.inst_count(2) == 1 and ic.inst_count(3) is None
        assert ic.seg_time == pytest.approx(0.75)  # a's 0.5 s + b's 0.25 s
        assert dict(ic.seg_time_by_segmenter) == {"a": 0.5, "b": 0.25}

    @pytest.mark.parametrize("rule, extra, factor, expected", [("n_plus", 1, 2, 3), ("n_plus", 0, 2, 2),
                                                               ("n_plus", 2, 2, 4), ("times", 1, 2, 4)])
    def test_m_rules(self, rule, extra, factor, expected):
        cfg = IngestionConfig(m_rule=rule, extra_masks=extra, masks_factor=factor)
        assert masks_per_segmenter(2, cfg, "localization") == expected
        dets = [det(1, 0.01 * i) for i in range(10)]
        out = candidate_masks({"a": dets}, [Target(1, 0, 1, 2)], cfg, "localization")
        assert ids(out[(1, 0)].candidates) == [(1, i) for i in range(9, 9 - expected, -1)]

    def test_ties_are_deterministic(self):
        dets = [det(1, 0.5), det(1, 0.7), det(1, 0.5), det(1, 0.5)]
        for _ in range(2):
            out = candidate_masks({"a": dets}, [Target(1, 0, 1, 2)], IngestionConfig(), "localization")
            assert ids(out[(1, 0)].candidates) == [(1, 1), (1, 0), (1, 2)]

    def test_images_without_detections_and_other_images(self):
        dets = [det(1, 0.5, im=3), det(1, 0.9, im=4)]
        out = candidate_masks({"a": dets}, [Target(1, 0, 1, 1), Target(1, 3, 1, 1)], IngestionConfig(), "localization")
        assert sorted(out) == [(1, 0), (1, 3)]
        assert out[(1, 0)].candidates == () and out[(1, 0)].seg_time == -1.0
        assert ids(out[(1, 3)].candidates) == [(1, 0)]

    def test_errors(self):
        with pytest.raises(DataError, match="inst_count"):
            candidate_masks({"a": []}, [Target(1, 0, 1, None)], IngestionConfig(), "localization")
        with pytest.raises(ConfigError, match="m_rule"):
            candidate_masks({"a": []}, [Target(1, 0, 1, 1)], IngestionConfig(m_rule="2n"), "localization")
        with pytest.raises(ConfigError, match="task"):
            candidate_masks({"a": []}, [Target(1, 0, 1, 1)], IngestionConfig(), "tracking")


class TestDetection:
    def test_threshold_and_cap_every_object(self):
        a = [det(1, s) for s in np.linspace(0.0, 1.0, 11)] + [det(5, 0.41), det(5, 0.39), det(2, 0.4, im=9)]
        cfg = IngestionConfig(detection_max_masks=4)
        out = candidate_masks({"a": a}, [Target(1, 0)], cfg, "detection")
        ic = out[(1, 0)]
        assert ids(ic.candidates) == [(1, 10), (1, 9), (1, 8), (1, 7), (5, 11)]
        assert list(ic.obj_ids) == [1, 5] and list(ic.inst_counts) == [-1, -1]
        # default M = 100 keeps all seven masks of object 1 with score >= 0.4 (0.4 itself is kept)
        out = candidate_masks({"a": a}, [Target(1, 0)], IngestionConfig(), "detection")
        assert [c.score for c in out[(1, 0)].for_object(1)] == pytest.approx([1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4])


def test_round_trip_arrays_with_string_and_list_rles():
    dets = [det(1, 0.9, counts="52203"), det(1, 0.8, counts=[1, 2, 3]), det(2, 0.7)]
    out = candidate_masks({"x": dets, "y": dets[:1]}, [Target(1, 0, 1, 2), Target(1, 0, 2, 1)],
                          IngestionConfig(), "localization")
    ic = out[(1, 0)]
    d = ic.to_arrays()
    assert all(v.dtype != object for v in d.values())
    back = ImageCandidates.from_arrays(d)
    assert back == ic
    assert back.candidates[0].mask_rle == {"counts": "52203", "size": [2, 4]}
    assert candidates_from_arrays(candidates_to_arrays(out)) == out
