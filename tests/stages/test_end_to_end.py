"""End to end on the tiny synthetic dataset: oracle masks, default backends (XFeat + FPFH), the
default configuration (paper settings): >= 90 % of the targets with visib_fract >= 0.5 get a pose
with MSSD < 0.1 x diameter (the evaluation package's MSSD and symmetries)."""
import numpy as np
import pytest

import stages_helpers as h
from bopbench.datasets.bop import BopDataset
from bopbench.datasets.detections import read_detections
from bopbench.evaluation.pose_error import mssd
from bopbench.evaluation.symmetries import symmetry_transforms
from bopbench.stages.config import MethodConfig
from bopbench.stages.pose_estimation import image_poses
from bopbench.stages.query_caching import query_features
from bopbench.stages.segmentation_ingestion import candidate_masks


@pytest.mark.slow
def test_tiny_synth_oracle_masks_default_backends(tiny_synth_root):
    ds = BopDataset.open(tiny_synth_root, "synth")
    cfg = MethodConfig()
    vis, geo = h.backends()
    cands = candidate_masks({"oracle": read_detections(ds.default_detections("oracle"))}, ds.targets_bop19(),
                            cfg.ingestion, cfg.task)
    rend = h.renderer(cfg.query.image_size, cfg.query.image_size)
    queries = {o: query_features(ds.model(o), ds.objects[o], cfg.query, vis, geo, rend) for o in ds.obj_ids}
    for q in queries.values():
        assert 0.3 * cfg.query.n_points < len(q.points) <= cfg.query.n_points
        assert q.n_views == 162 and q.view_counts.min() >= cfg.query.min_views
    hits, errors = [], []
    for (scene_id, im_id), ic in sorted(cands.items()):
        final, secs, chains = image_poses(ds.rgb(scene_id, im_id), ds.depth_mm(scene_id, im_id),
                                          ds.camera(scene_id, im_id).K, ic, queries, cfg, vis, geo)
        assert set(secs) == {"target_features", "matching", "refinement", "nms"}
        for obj_id in set(ic.obj_ids.tolist()):  # localization: N poses per target object at most
            assert sum(p.obj_id == obj_id for p in final) <= ic.inst_count(obj_id)
        for gt, info in zip(ds.gt(scene_id, im_id), ds.gt_info(scene_id, im_id)):
            if info.visib_fract < 0.5:
                continue
            obj = ds.objects[gt.obj_id]
            pts, syms = ds.model_eval(gt.obj_id).vertices, symmetry_transforms(obj)
            e = min((mssd(p.R, p.t, gt.R, gt.t, pts, syms) for p in final if p.obj_id == gt.obj_id), default=np.inf)
            hits.append(e < 0.1 * obj.diameter)
            errors.append((scene_id, im_id, gt.obj_id, round(e / obj.diameter, 3)))
    assert len(hits) >= 20
    assert np.mean(hits) >= 0.9, [e for e, ok in zip(errors, hits) if not ok]
