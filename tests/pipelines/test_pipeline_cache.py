"""The content-addressed cache and the DAG: fill / read back / change one input.

Uses the stand-in stages of toy_stages.py on a hand-made mini dataset (6 images, 2 objects):
the assertions are about which nodes ran, which is independent of what the stages compute.
"""
from __future__ import annotations

import threading

import numpy as np
import pytest

from bopbench.core.errors import DataError
from bopbench.datasets.results import read_results_csv
from bopbench.pipelines.cache import Cache, node_key, stage_of
from bopbench.pipelines.config import build_config
from bopbench.pipelines.run import failure_summary, parse_ensembles, run_benchmark


def ran_units(run):
    """stage -> sorted units of the nodes that computed (ok or not) in this invocation."""
    out = {}
    for m in run.metas.values():
        if m.get("ran"):
            u = m["unit"]
            out.setdefault(m["stage"], []).append(tuple(u) if isinstance(u, list) else u)
    return {k: sorted(v) for k, v in out.items()}


IMAGES = [(1, i) for i in range(6)]
GOOD = [(1, i) for i in range(1, 6)]  # image 0 has no depth: it fails every time (failures are not cached)


class TestCacheStore:
    def test_put_read_back_atomic(self, tmp_path):
        c = Cache(tmp_path)
        k = node_key("matching", "1", {"k": 10}, ["a", "b"], 0)
        assert stage_of(k) == "matching" and not c.has(k)
        c.put(k, {"x": np.arange(5.0), "s": np.array(["a", "bb"])}, {"seconds": 1.5})
        assert c.has(k) and c.meta(k)["seconds"] == 1.5
        d = c.arrays(k)
        assert d["x"].tolist() == [0, 1, 2, 3, 4] and d["s"].tolist() == ["a", "bb"]
        assert not list((tmp_path / "matching").glob("*.tmp*"))
        assert c.info() == {"matching": {"entries": 1, "bytes": c.info()["matching"]["bytes"]}}
        assert c.clear() == 1 and not c.has(k)

    def test_keys_depend_on_every_part(self):
        base = node_key("matching", "1", {"k": 10}, ["a"], 0)
        assert base == node_key("matching", "1", {"k": 10}, ["a"], 0)
        others = [node_key("refinement", "1", {"k": 10}, ["a"], 0), node_key("matching", "2", {"k": 10}, ["a"], 0),
                  node_key("matching", "1", {"k": 1}, ["a"], 0), node_key("matching", "1", {"k": 10}, ["b"], 0),
                  node_key("matching", "1", {"k": 10}, ["a"], 1)]
        assert len({base, *others}) == 6

    def test_concurrent_writers_same_key(self, tmp_path):
        c = Cache(tmp_path)
        k = node_key("nms", "1", {}, [], None)
        arr = np.random.default_rng(0).normal(size=(200, 200))
        errors = []

        def write():
            try:
                for _ in range(5):
                    c.put(k, {"a": arr}, {"ok": True})
                    assert np.array_equal(c.arrays(k)["a"], arr)
            except Exception as exc:  # pragma: no cover - reported below
                errors.append(exc)
        ts = [threading.Thread(target=write) for _ in range(4)]
        [t.start() for t in ts]
        [t.join() for t in ts]
        assert not errors and np.array_equal(c.arrays(k)["a"], arr)
        assert not [p for p in (tmp_path / "nms").iterdir() if ".tmp" in p.name]

    def test_missing_entry_message(self, tmp_path):
        with pytest.raises(DataError, match="cache value missing"):
            Cache(tmp_path).arrays("nms-0123")


class TestFillReadChange:
    def test_cold_warm_k_segmenter(self, toy_opts):
        # cold: every node runs
        opts = toy_opts()
        cold = run_benchmark(opts)
        r = ran_units(cold)
        assert r["ingestion"] == ["sa"] and r["query_caching"] == [1, 2]
        for s in ("target_features", "matching", "refinement", "nms"):
            assert r[s] == (IMAGES if s == "target_features" else GOOD), s
        csv_cold = cold.results[0].csv_path.read_text()
        assert len(read_results_csv(cold.results[0].csv_path)) == 2 * len(GOOD)

        # warm: nothing computes (only the always-failing image 0 is retried), same CSV poses
        warm = run_benchmark(opts)
        assert ran_units(warm) == {"target_features": [(1, 0)]}
        assert _poses(warm.results[0].csv_path) == _poses(cold.results[0].csv_path)
        assert warm.results[0].metrics["cache_hits"] > 0
        # the time column of cached nodes is their stored compute time
        assert warm.results[0].csv_path.read_text() == csv_cold

        # matching.k changed: matching, refinement, NMS only
        opts_k = toy_opts(cfg=build_config(overrides=["matching.k=2"]))
        rk = ran_units(run_benchmark(opts_k))
        assert rk == {"target_features": [(1, 0)], "matching": GOOD, "refinement": GOOD, "nms": GOOD}

        # a refinement-only change leaves matching cached
        rr = ran_units(run_benchmark(toy_opts(cfg=build_config(overrides=["matching.k=2", "refinement.alpha=0.5"]))))
        assert rr == {"target_features": [(1, 0)], "refinement": GOOD, "nms": GOOD}

        # a new segmenter: its ingestion, and the per-image nodes of the one image it reports
        rs = ran_units(run_benchmark(toy_opts(ensembles=[("sa", "sb")])))
        assert rs == {"ingestion": ["sb"], "target_features": [(1, 0), (1, 1)], "matching": [(1, 1)],
                      "refinement": [(1, 1)], "nms": [(1, 1)]}

    def test_several_ensembles_share_nodes(self, toy_opts):
        run = run_benchmark(toy_opts(ensembles=parse_ensembles(None, "sa;sb;sa,sb")))
        assert [r.label for r in run.results] == ["sa", "sb", "sa+sb"]
        r = ran_units(run)
        # sa+sb shares every node with sa but image 1's; sb alone has nodes for all 6 images
        # (5 of them without candidates, image 0 included: nothing to fail on)
        assert r["matching"] == sorted(GOOD + IMAGES + [(1, 1)])
        sb = run.results[1]
        assert sb.failed == {} and run.results[0].failed.keys() == {(1, 0)}
        assert {e.im_id for e in read_results_csv(sb.csv_path)} == {1}

    def test_limit_images(self, toy_opts):
        run = run_benchmark(toy_opts(limit_images=3))
        assert run.results[0].n_images == 3
        assert ran_units(run)["target_features"] == IMAGES[:3]


class TestFailures:
    def test_failed_image_recorded_run_goes_on(self, toy_opts):
        run = run_benchmark(toy_opts())
        res = run.results[0]
        assert list(res.failed) == [(1, 0)]
        assert "no valid depth inside the mask" in res.failed[(1, 0)] or "all 4 candidates failed" in res.failed[(1, 0)]
        assert res.metrics["failed_images"] == 1 and res.n_images == 6
        assert "1 of 6 images failed" in failure_summary(run)
        assert (res.out_dir / "failures.json").read_text().count("1/0") == 1

    def test_missing_detections_message(self, toy_opts):
        with pytest.raises(DataError, match="default detections"):
            run_benchmark(toy_opts(ensembles=[("nosuch",)]))


def _poses(path):
    return sorted((e.scene_id, e.im_id, e.obj_id, round(e.score, 9), tuple(np.round(e.R.ravel(), 9)),
                   tuple(np.round(e.t, 6))) for e in read_results_csv(path))
