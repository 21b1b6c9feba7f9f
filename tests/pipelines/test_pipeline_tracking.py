"""MLflow tracking: parent and child runs with the schema of docs/CONTRACTS.md, read back
through MlflowClient; stage seconds against wall time; the CSV survives a tracking failure."""
from __future__ import annotations

import json

import pytest
from mlflow.tracking import MlflowClient
from pipelines_helpers import LIMIT, ONLINE

from bopbench.datasets.results import read_results_csv
from bopbench.pipelines.run import run_benchmark

CHILD_METRICS = ("AR", "AR_MSSD", "AR_MSPD", "mean_time", "fps", "cache_hits", "cache_misses", "failed_images",
                 "n_images", "sec_per_object_query_caching",
                 *[f"sec_per_image_{s}" for s in ("ingestion", "target_features", "matching", "refinement", "nms")])


def test_parent_and_child_runs_with_the_schema(real_ref):
    run = real_ref.run
    assert run.tracking_error is None
    c = MlflowClient(real_ref.uri)
    exp = c.get_experiment_by_name("t")
    runs = c.search_runs([exp.experiment_id])
    parents = [r for r in runs if r.data.tags.get("bopbench.role") == "parent"]
    children = [r for r in runs if r.data.tags.get("bopbench.role") == "child"]
    assert len(parents) == 1 and len(children) == 2 and parents[0].info.run_id == run.parent_run_id
    assert parents[0].info.status == "FINISHED"
    assert {r.data.tags["ensemble"] for r in children} == {"tight", "tight+bloated"}
    by_label = {r.label: r for r in run.results}
    for ch in children:
        t, m, p = ch.data.tags, ch.data.metrics, ch.data.params
        res = by_label[t["ensemble"]]
        assert ch.info.run_id == res.run_id and ch.info.status == "FINISHED"
        assert t["mlflow.parentRunId"] == parents[0].info.run_id
        assert (t["dataset"], t["config"], t["task"]) == ("synth", "freezev2", "localization")
        assert len(t["code_version"]) >= 7 and "machine.cpu_count" in t and "machine.gpu" in t
        for k in CHILD_METRICS:
            assert k in m, k
            assert m[k] == pytest.approx(res.metrics[k]), k
        assert "AR_VSD" not in m  # not evaluated in this run (metrics mssd, mspd)
        # AR: the mean of the evaluated metrics' ARs (BOP19), and the run's own evaluation file's
        assert m["AR"] == pytest.approx((m["AR_MSSD"] + m["AR_MSPD"]) / 2, abs=1e-9)
        assert m["AR"] == pytest.approx(res.evaluation["AR"], abs=1e-9) and m["AR"] > 0
        assert m["n_images"] == LIMIT and m["failed_images"] == 0
        assert m["fps"] == pytest.approx(1 / m["mean_time"])
        assert m["cache_misses"] > 0 and m["sec_per_object_query_caching"] > 0
        recalls = {k: v for k, v in m.items() if k.startswith("recall_obj_") and "_ci_" not in k}
        assert recalls and set(recalls) == {f"recall_obj_{o}" for o in res.evaluation["per_object"]}
        # params: the whole config (dotted keys) and the ensemble
        assert p["matching.ransac_iterations"] == "500" and p["matching.k"] == "10" and p["ensemble"] == t["ensemble"]
        assert {"query.n_points", "target.mode", "backends.visual", "refinement.alpha", "nms.dist_rel"} <= set(p)
        assert {a.path for a in c.list_artifacts(ch.info.run_id)} >= {"results", "eval", "config"}
        assert [a.path for a in c.list_artifacts(ch.info.run_id, "results")] == [f"results/freezev2-{res.label}_synth-test.csv"]
        (res.out_dir / "dl").mkdir(exist_ok=True)
        local = c.download_artifacts(ch.info.run_id, f"results/freezev2-{res.label}_synth-test.csv", str(res.out_dir / "dl"))
        assert open(local).read() == res.csv_path.read_text()
        ev = json.loads(open(c.download_artifacts(ch.info.run_id, "eval/evaluation.json",
                                                  str(res.out_dir / "dl"))).read())
        assert ev["AR"] == pytest.approx(m["AR"])


def test_stage_seconds_account_for_pose_wall_time(real_ref):
    """Cold, one thread: the seconds of the pose-stage nodes account for their measured wall time.

    With one thread the nodes run one after the other, so their seconds cannot exceed the wall time;
    what is left is the scheduler's dispatch and the cache writes between nodes: 5-15 % of it on the
    2-core machine with the suite's two workers side by side (2026-12-18), more under other load. A
    node that stopped counting a part of its work (the visual backbone, ICP) would fall below 75 %.
    """
    run = real_ref.run
    node_sec = sum(m["seconds"] for m in run.metas.values() if m["stage"] in ONLINE and m["ran"])
    wall = run.wall_seconds["online"]
    assert 0.75 * wall <= node_sec <= 1.02 * wall, (node_sec, wall)
    # per ensemble: the per-image stage seconds are its nodes' seconds (shared nodes count in both)
    for r in run.results:
        per_image = sum(r.metrics[f"sec_per_image_{s}"] for s in ONLINE) * r.n_images
        own = sum(run.metas[k]["seconds"] for s in ONLINE for k in r.node_keys(s))
        assert per_image == pytest.approx(own, rel=1e-9)
        assert per_image <= node_sec * (1 + 1e-9)
        # the CSV's time = segmentation + pose seconds of the image, one value per image
        for e in read_results_csv(r.csv_path):
            assert e.time == pytest.approx(r.image_times[(e.scene_id, e.im_id)], rel=1e-6) and e.time > 0
    assert real_ref.wall > run.wall_seconds["online"] + run.wall_seconds["query_caching"]


def test_csv_written_before_tracking(toy_opts, tmp_path):
    """A tracking store that cannot be opened loses nothing: CSV, evaluation input and config are on disk."""
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the store's folder should be")
    run = run_benchmark(toy_opts(track=True, tracking_uri=f"sqlite:///{blocker / 'sub' / 'mlflow.db'}"))
    assert run.tracking_error and run.parent_run_id is None
    res = run.results[0]
    assert len(read_results_csv(res.csv_path)) == 10
    assert (res.out_dir / "config.json").is_file() and (res.out_dir / "failures.json").is_file()
