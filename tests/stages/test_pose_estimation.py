"""The one chain's rules (stages/pose_estimation), shared by the DAG nodes and image_poses:
which errors skip a candidate, the per-candidate RANSAC seed, the per-image NMS."""
from dataclasses import replace

import numpy as np
import pytest

from bopbench.core.errors import BackendError, DataError
from bopbench.stages.config import MethodConfig
from bopbench.stages.pose_estimation import (candidate_seed, image_final_poses, invalid_pose, is_candidate_error,
                                             nms_rule)
from bopbench.stages.segmentation_ingestion import Candidate, candidate_digest


def _cand(obj_id=1, det_index=0, score=0.9):
    return Candidate(obj_id=obj_id, segmenter="oracle", score=score, mask_rle={"counts": [0, 4, 12], "size": [4, 4]},
                     bbox=(0.0, 0.0, 1.0, 4.0), det_index=det_index)


def _pose(obj_id, s_final, t, diameter=100.0):
    p = invalid_pose(_cand(obj_id), diameter, "s_icp")
    return replace(p, valid=True, s_final=float(s_final), t=np.asarray(t, float))


def test_candidate_errors_are_data_and_value_errors_but_not_backend_errors():
    assert is_candidate_error(DataError("empty mask")) and is_candidate_error(ValueError("no depth"))
    assert not is_candidate_error(BackendError("no weights")) and not is_candidate_error(RuntimeError("bug"))



def test_a_stage_declared_to_skip_skips_candidate_errors_only():
    from bopbench.core.stage_names import StageName
    from bopbench.stages.stage_registry import Skipped, StageSpec, call_stage

    def fn(x):
        raise x

    spec = StageSpec(StageName("s", "candidate", None, "#000000", online=True), fn, ("x",), object, lambda c: {}, (),
                     skips=True)
    assert call_stage(spec, {"x": ValueError("no depth")}.get, None) == Skipped("ValueError: no depth")
    with pytest.raises(KeyError):
        call_stage(spec, {"x": KeyError("bug")}.get, None)
    with pytest.raises(ValueError, match="no depth"):  # a stage not declared to skip fails its image
        call_stage(replace(spec, skips=False), {"x": ValueError("no depth")}.get, None)


def test_candidate_seed_follows_the_candidate_content_and_the_run_seed():
    a, b = candidate_digest(_cand()), candidate_digest(_cand(det_index=1))
    assert a == candidate_digest(_cand()) and a != b
    assert candidate_seed(0, a) == candidate_seed(0, a)
    assert len({candidate_seed(0, a), candidate_seed(0, b), candidate_seed(1, a)}) == 3


def test_image_nms_per_object_with_each_poses_own_diameter():
    # two poses of object 2, 30 mm apart: suppressed with its own 1000 mm diameter, kept with 100 mm
    by_obj = {2: [_pose(2, 0.8, [0, 0, 500], 1000.0), _pose(2, 0.9, [30, 0, 500], 1000.0)],
              1: [_pose(1, 0.5, [0, 0, 500]), _pose(1, 0.7, [30, 0, 500])]}
    cfg = MethodConfig(task="detection")
    out = image_final_poses(by_obj, lambda o: None, nms_rule(cfg))
    assert [(o, p.s_final) for o, p in out] == [(1, 0.7), (1, 0.5), (2, 0.9)]
    seen = []
    image_final_poses(by_obj, {1: 1, 2: 3}.get, lambda poses, n: seen.append((poses[0].obj_id, n)) or [])
    assert seen == [(1, 1), (2, 3)]


def test_localization_object_without_instance_count_is_a_data_error():
    with pytest.raises(DataError, match="inst_count"):
        image_final_poses({1: [_pose(1, 0.5, [0, 0, 500])]}, lambda o: None, nms_rule(MethodConfig()))


def test_result_records_are_strict_about_missing_fields_and_dtypes():
    from bopbench.stages.refinement import RefinedPose
    from bopbench.stages.segmentation_ingestion import ImageCandidates

    p = _pose(1, 0.5, [0, 0, 500])
    d = p.to_arrays()
    assert RefinedPose.from_arrays(d) == p and d["n_dense"].dtype == np.int64 and d["valid"].dtype == bool
    with pytest.raises(DataError, match="RefinedPose field 'hyp_index' is missing"):
        RefinedPose.from_arrays({k: v for k, v in d.items() if k != "hyp_index"})
    with pytest.raises(DataError, match="RefinedPose field 's_final' has dtype <U3"):
        RefinedPose.from_arrays({**d, "s_final": np.array("0.5")})
    with pytest.raises(DataError, match="RefinedPose field 'R' has dtype object"):
        RefinedPose.from_arrays({**d, "R": np.array([None], dtype=object)})
    ic = ImageCandidates(scene_id=1, im_id=0, candidates=(_cand(),), obj_ids=np.array([1]), inst_counts=np.array([1]),
                         seg_time=0.25, seg_time_by_segmenter=(("oracle", 0.25),))
    a = ic.to_arrays()
    assert ImageCandidates.from_arrays(a) == ic
    with pytest.raises(DataError, match="ImageCandidates field 'cand_score' is missing"):
        ImageCandidates.from_arrays({k: v for k, v in a.items() if k != "cand_score"})
    with pytest.raises(DataError, match="ImageCandidates field 'cand_bbox' has dtype float64 and 1 dimension"):
        ImageCandidates.from_arrays({**a, "cand_bbox": a["cand_bbox"].reshape(-1)})
