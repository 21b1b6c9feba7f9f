"""NMS: duplicates by translation are suppressed, distinct instances kept."""
from __future__ import annotations

import numpy as np
import pytest

from bopbench.core.errors import DataError
from bopbench.stages.config import NMSConfig
from bopbench.stages.nms import final_poses
from bopbench.stages.refinement import RefinedPose


def pose(t, s, obj_id=1, valid=True, im_id=0, tag=-1) -> RefinedPose:
    return RefinedPose(
        R=np.eye(3), t=np.asarray(t, dtype=np.float64), s_coarse=s, s_fine=s, s_icp=s, s_final=s, s_icp_visible=s,
        icp_fitness=1.0, icp_rmse=0.0, n_icp_source=10, n_dense=10, valid=valid, seconds=0.0, coarse_seconds=0.0,
        obj_id=obj_id, segmenter="a", mask_score=0.5, det_index=tag, scene_id=1, im_id=im_id, diameter=100.0,
    )


def test_suppresses_duplicates_keeps_distinct_detection():
    poses = [
        pose([0, 0, 500], 0.5, tag=0),
        pose([5, 0, 500], 0.9, tag=1),  # duplicate of 0 (5 mm < 10 mm), better
        pose([200, 0, 500], 0.3, tag=2),  # another instance
        pose([203, 4, 500], 0.2, tag=3),  # duplicate of 2
        pose([0, 11, 500], 0.4, tag=4),  # 11 mm from tag 1's position... but 11.2 mm from tag 1: kept
    ]
    kept = final_poses(poses, None, 100.0, NMSConfig(), "detection")
    assert [p.det_index for p in kept] == [1, 4, 2]


def test_localization_keeps_n_best_survivors():
    poses = [pose([0, 0, 500], 0.5, tag=0), pose([1, 0, 500], 0.9, tag=1), pose([300, 0, 500], 0.3, tag=2),
             pose([600, 0, 500], 0.2, tag=3)]
    assert [p.det_index for p in final_poses(poses, 1, 100.0, NMSConfig(), "localization")] == [1]
    assert [p.det_index for p in final_poses(poses, 2, 100.0, NMSConfig(), "localization")] == [1, 2]
    assert len(final_poses(poses, 5, 100.0, NMSConfig(), "localization")) == 3  # only 3 distinct


def test_invalid_dropped_groups_separate_and_radius_scales():
    poses = [pose([0, 0, 500], 0.99, valid=False, tag=0), pose([0, 0, 500], 0.5, tag=1),
             pose([0, 0, 500], 0.6, obj_id=2, tag=2), pose([0, 0, 500], 0.7, im_id=1, tag=3)]
    kept = final_poses(poses, None, {1: 100.0, 2: 100.0}, NMSConfig(), "detection")
    assert sorted(p.det_index for p in kept) == [1, 2, 3]
    # 15 mm apart: duplicates with a 0.2 x 100 mm radius, distinct with 0.1 x 100 mm
    two = [pose([0, 0, 500], 0.5, tag=0), pose([15, 0, 500], 0.4, tag=1)]
    assert len(final_poses(two, None, 100.0, NMSConfig(dist_rel=0.2), "detection")) == 1
    assert len(final_poses(two, None, None, NMSConfig(), "detection")) == 2  # per-pose diameter field


def test_ties_keep_input_order_and_errors():
    poses = [pose([0, 0, 500], 0.5, tag=7), pose([1, 0, 500], 0.5, tag=8)]
    assert [p.det_index for p in final_poses(poses, 1, 100.0, NMSConfig(), "localization")] == [7]
    with pytest.raises(DataError, match="inst_count"):
        final_poses(poses, None, 100.0, NMSConfig(), "localization")
    with pytest.raises(DataError, match="diameter"):
        final_poses(poses, None, {2: 10.0}, NMSConfig(), "detection")
    assert final_poses([], 2, 100.0, NMSConfig(), "localization") == []
