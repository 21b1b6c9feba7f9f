"""End to end with the real stages on the tiny synthetic dataset: CSV, evaluation, MLflow."""
from __future__ import annotations

import json

import pytest
from pipelines_helpers import FAST
from mlflow.tracking import MlflowClient

from bopbench.datasets.results import read_results_csv
from bopbench.pipelines.config import build_config
from bopbench.pipelines.run import RunOptions, run_benchmark


@pytest.mark.timeout(300)
def test_mlflow_parent_child_metrics_and_stage_times(synth_root, tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    opts = RunOptions(dataset="synth", bop_root=synth_root, ensembles=[("tight",), ("tight", "bloated")],
                      cfg=build_config("freezev2", FAST), out_dir=tmp_path / "out", cache_dir=tmp_path / "cache",
                      limit_images=2, metrics=("mssd", "mspd"), tracking_uri=uri, experiment="t", threads=1,
                      progress=False)
    run = run_benchmark(opts)
    assert run.tracking_error is None
    # the CSV was written, with one time per image = segmentation + pose seconds
    res = run.results[0]
    est = read_results_csv(res.csv_path)
    assert est and {(e.scene_id, e.im_id) for e in est} <= set(res.image_times)
    for e in est:
        assert e.time == pytest.approx(res.image_times[(e.scene_id, e.im_id)], rel=1e-6)
        assert e.time > 0

    c = MlflowClient(uri)
    exp = c.get_experiment_by_name("t")
    runs = c.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("bopbench.role") == "parent"]
    children = [r for r in runs if r.data.tags.get("bopbench.role") == "child"]
    assert len(parents) == 1 and len(children) == 2
    assert {r.data.tags["ensemble"] for r in children} == {"tight", "tight+bloated"}
    for ch in children:
        t, m, p = ch.data.tags, ch.data.metrics, ch.data.params
        assert t["mlflow.parentRunId"] == parents[0].info.run_id
        assert (t["dataset"], t["config"], t["task"]) == ("synth", "freezev2", "localization")
        assert "code_version" in t and "machine.cpu_count" in t
        for k in ("AR", "AR_MSSD", "AR_MSPD", "mean_time", "fps", "cache_hits", "cache_misses", "failed_images",
                  "n_images", "sec_per_object_query_caching",
                  *[f"sec_per_image_{s}" for s in ("ingestion", "target_features", "matching", "refinement", "nms")]):
            assert k in m, k
        assert 0 <= m["AR"] <= 1 and m["n_images"] == 2
        assert m["fps"] == pytest.approx(1 / m["mean_time"])
        assert any(k.startswith("recall_obj_") for k in m)
        assert p["matching.ransac_iterations"] == "500" and p["ensemble"] == t["ensemble"]
        arts = {a.path for a in c.list_artifacts(ch.info.run_id)}
        assert {"results", "eval", "config"} <= arts
        csv = c.list_artifacts(ch.info.run_id, "results")[0].path
        assert csv == "results/freezev2_synth-test.csv"
    ev = json.loads((res.out_dir / "evaluation.json").read_text())
    assert ev["AR"] == pytest.approx(children[0].data.metrics["AR"]) or \
        ev["AR"] == pytest.approx(children[1].data.metrics["AR"])

    # the stage seconds account for the wall time of the pose stages (one thread, cold cache)
    online = sum(run.results[0].metrics[f"sec_per_image_{s}"] for s in ("target_features", "matching",
                                                                       "refinement", "nms")) * 2
    union_extra = [m for m in run.metas.values() if m["stage"] in ("target_features", "matching", "refinement", "nms")]
    total = sum(m["seconds"] for m in union_extra)
    assert total == pytest.approx(run.wall_seconds["online"], rel=0.10)
    assert online <= total + 1e-9
