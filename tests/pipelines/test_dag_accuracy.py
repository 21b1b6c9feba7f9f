"""Accuracy of the production path: the DAG that ``make bench`` runs (``freezev2-fast`` on the
synthetic dataset), here on the tiny synthetic dataset with the oracle masks. (The same check at
the paper's full settings, 162 views and 10 000 RANSAC iterations, called the stages directly; it
took 564 s of the suite's 2114 s on a 2-core machine under a load of about 12 on 2026-12-18, for no
path of its own: the settings' effects are tested per stage, e.g. tests/stages/test_query_caching.py.)

Where the floors come from: measured on 2026-12-18 (tiny synthetic preset, seed 0, freezev2-fast,
oracle masks; this test with a print of the values): 22 of 26 targets with visib_fract >= 0.5 get a
pose with MSSD < 0.1 x diameter (0.846), AR_MSSD 0.800. The floors allow one target fewer
(21 / 26 = 0.808 >= 0.8) and AR_MSSD 0.05 lower (one target lost entirely costs about 1 / 26 =
0.04 of it); no independent bound exists for this synthetic data. Re-measure them when the
generator's output changes (datasets/synth.py GENERATOR_VERSION).
"""
from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from bopbench.datasets.bop import BopDataset
from bopbench.datasets.results import read_results_csv
from bopbench.evaluation.pose_error import mssd
from bopbench.evaluation.symmetries import symmetry_transforms
from bopbench.pipelines.config import build_config
from bopbench.pipelines.run import RunOptions, run_benchmark


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_bench_dag_oracle_masks_accuracy(tiny_synth_root, tmp_path):
    opts = RunOptions(dataset="synth", bop_root=tiny_synth_root, ensembles=[("oracle",)],
                      cfg=build_config("freezev2-fast"), out_dir=tmp_path / "out", cache_dir=tmp_path / "cache",
                      metrics=("mssd",), track=False, progress=False)
    run = run_benchmark(opts)
    res = run.results[0]
    assert not res.failed
    ds = BopDataset.open(tiny_synth_root, "synth")
    ests = read_results_csv(res.csv_path)
    # localization: at most the target's instance count of poses per (image, object)
    counts = Counter((e.scene_id, e.im_id, e.obj_id) for e in ests)
    inst = {(t.scene_id, t.im_id, t.obj_id): t.inst_count for t in ds.targets_bop19()}
    assert counts and all(n <= inst[k] for k, n in counts.items())
    hits = []
    for s in ds.scene_ids:
        for i in ds.image_ids(s):
            for gt, info in zip(ds.gt(s, i), ds.gt_info(s, i)):
                if info.visib_fract < 0.5:
                    continue
                obj = ds.objects[gt.obj_id]
                pts, syms = ds.model_eval(gt.obj_id).vertices, symmetry_transforms(obj)
                e = min((mssd(p.R, p.t, gt.R, gt.t, pts, syms) for p in ests
                         if (p.scene_id, p.im_id, p.obj_id) == (s, i, gt.obj_id)), default=np.inf)
                hits.append(e < 0.1 * obj.diameter)
    assert len(hits) >= 20
    assert np.mean(hits) >= 0.8, np.mean(hits)
    ev = json.loads((res.csv_path.parent / "evaluation.json").read_text())
    assert ev["AR_MSSD"] >= 0.75, ev["AR_MSSD"]
    _check_queries(run, opts)


def _check_queries(run, opts) -> None:
    """Every object's cached query: the preset's views (an icosphere of subdivision s has
    10 * 4**s + 2 vertices), points seen in at least min_views of them, most of n_points kept."""
    from bopbench.pipelines.cache import Cache
    from bopbench.stages.query_caching import QueryFeatures

    q_cfg = opts.cfg.query
    keys = [k for k, m in run.metas.items() if m.get("stage") == "query_caching" and m.get("ok")]
    assert len(keys) == 3  # the tiny preset's objects
    for k in keys:
        q = QueryFeatures.from_arrays(Cache(opts.cache_dir).arrays(k))
        assert q.n_views == 10 * 4 ** q_cfg.icosphere_subdivisions + 2
        assert q.view_counts.min() >= q_cfg.min_views
        assert 0.3 * q_cfg.n_points < len(q.points) <= q_cfg.n_points
