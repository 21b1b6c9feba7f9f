"""The stage registry: one declaration per stage, from which the DAG keys, the tracking and the
report derive theirs. Adding a stage to a (test) registry is the only edit needed for it to get
nodes and keys, its typed values stored and read back by the generic node runner, tracked seconds
and progress metrics, and a bar in the stage-time figure; the in-memory executor runs the same
declarations to the same values."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bopbench.core.stage_names import STAGE_NAMES, StageName, per_image_stages
from bopbench.pipelines.cache import Cache
from bopbench.pipelines.dag import stage_config
from bopbench.pipelines.registry import REGISTRY, StageSpec
from bopbench.pipelines.run import run_benchmark
from bopbench.reports.runs import STAGES, load_runs
from bopbench.reports.stage_times import stage_figure, stage_times
from bopbench.stages.stage_registry import Skipped, run_candidate, run_image


class Twice:
    """The echo stage's typed result: the refined score, doubled."""

    def __init__(self, twice):
        self.twice = np.asarray(twice, np.float64)

    def to_arrays(self):
        return {"twice": self.twice}

    @classmethod
    def from_arrays(cls, d):
        return cls(d["twice"])

    def node_meta(self):
        return {"echoed": float(self.twice)}


def echo(refinement, cfg):
    """A stand-in per-candidate stage: the refined score, doubled (its named input: the refinement's result)."""
    return Twice(2.0 * np.asarray(refinement.s_final, np.float64))


ECHO = StageSpec(StageName("echo", "candidate", "per_image", "#123456", online=True), echo, ("refinement", "cfg"),
                 Twice, lambda cfg: {"echo": cfg.matching.k}, ("bopbench.stages.nms",),
                 inputs=("refinement", "query"), deps=("refinement",))


def _with_echo():
    from toy_stages import TOY_REGISTRY

    return TOY_REGISTRY.with_stage(ECHO, after="refinement")


WITH_ECHO = REGISTRY.with_stage(ECHO, after="refinement")


def test_declarations_agree_across_layers():
    # the report's stage list, the tracked metrics and the pipeline's stages come from one table
    assert REGISTRY.stage_names() == STAGE_NAMES
    assert STAGES == ("ingestion", "target_features", "matching", "refinement", "nms")
    assert [s.metric for s in per_image_stages()] == [f"sec_per_image_{s}" for s in STAGES]
    assert [s.name for s in REGISTRY.online()] == ["target_features", "matching", "refinement", "nms"]
    assert WITH_ECHO.names()[-3:] == ("refinement", "echo", "nms")
    assert stage_config("echo", dataclasses.replace(_cfg(), matching=dataclasses.replace(_cfg().matching, k=7)),
                        WITH_ECHO) == {"echo": 7}


def test_bad_declarations_are_refused():
    with pytest.raises(ValueError, match="declared twice"):
        REGISTRY.with_stage(REGISTRY.spec("nms"))
    late = dataclasses.replace(ECHO, inputs=("nms_later",))
    with pytest.raises(ValueError, match="'nms_later' is neither"):
        REGISTRY.with_stage(late, after="refinement")
    with pytest.raises(KeyError, match="unknown stage 'nope'"):
        REGISTRY.spec("nope")
    with pytest.raises(ValueError, match="'echo': a stage with a function declares its result type"):
        REGISTRY.with_stage(dataclasses.replace(ECHO, result=None), after="refinement")
    with pytest.raises(KeyError, match="unknown stage 'nope'"):
        REGISTRY.replacing("nope", fn=echo)


def _cfg():
    from bopbench.pipelines.config import build_config

    return build_config()


def test_a_registered_stage_gets_keys_metrics_and_a_bar(toy_opts, tmp_path):
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    base = run_benchmark(toy_opts(cache_dir=tmp_path / "c0", out_dir=tmp_path / "o0"))
    run = run_benchmark(toy_opts(track=True, tracking_uri=uri, registry=_with_echo()))
    ens, ens0 = run.results[0], base.results[0]

    # DAG keys: one echo node per candidate, the other stages' keys unchanged
    for im, ik in ens.image_keys.items():
        online = ik.online()
        assert list(online) == ["target_features", "matching", "refinement", "echo", "nms"]
        assert len(online["echo"]) == len(online["refinement"]) > 0
        assert len(set(online["echo"]) & set(online["refinement"])) == 0
        assert {s: v for s, v in online.items() if s != "echo"} == ens0.image_keys[im].online()
    echo = {k: run.metas[k] for k in ens.node_keys("echo")}
    assert all(m["ok"] for m in echo.values())  # a candidate skipped upstream is skipped here too
    assert set(run.ran["echo"]) == {k for k, m in echo.items() if not m.get("skipped")} != set()
    for k in run.ran["echo"]:  # its value was computed from its own candidate's refinement
        c = next(c for ik in ens.image_keys.values() for c in ik.cands if c.echo == k)
        cache = Cache(tmp_path / "cache")
        assert np.array_equal(cache.arrays(k)["twice"], 2 * cache.arrays(c.refinement)["s_final"])
        assert run.metas[k]["echoed"] == float(cache.arrays(k)["twice"])  # the result's node_meta
    assert ens.metrics["sec_per_image_echo"] > 0
    assert "sec_per_image_echo_p90" in ens.metrics and "sec_per_image_echo" not in ens0.metrics

    # tracking: the child's seconds, the parent's progress
    from mlflow.tracking import MlflowClient

    client = MlflowClient(uri)
    parent = client.get_run(run.parent_run_id)
    n_echo = len(ens.node_keys("echo"))
    assert parent.data.metrics["nodes_done_echo"] == parent.data.metrics["nodes_total_echo"] == n_echo
    runs = load_runs(uri, "bopbench")
    assert runs[0].metrics["sec_per_image_echo"] == pytest.approx(ens.metrics["sec_per_image_echo"])

    # the report's stage-time figure: a bar with the declared colour, between refinement and nms
    st = stage_times(runs, WITH_ECHO.stage_names())
    assert st.names == ("ingestion", "target_features", "matching", "refinement", "echo", "nms")
    assert st.seconds["echo"] == (runs[0].metrics["sec_per_image_echo"],) and st.missing(0) == []
    bars = [t for t in stage_figure(st).data if t.name == "echo"]
    assert len(bars) == 1 and bars[0].marker.color == "#123456"
    assert "echo" not in stage_times(runs).names  # the default declarations do not know it



def test_the_in_memory_executor_runs_the_same_declarations(toy_opts, tmp_path):
    """The DAG's values equal the in-memory executor's on the same named inputs, the added stage included,
    and a candidate the DAG skipped is skipped in memory with the same reason."""
    from toy_stages import toy_query

    from bopbench.datasets.bop import BopDataset

    reg = _with_echo()
    opts = toy_opts(registry=reg)
    run = run_benchmark(opts)
    cache, cfg = Cache(opts.cache_dir), opts.cfg
    ds = BopDataset.open(opts.bop_root, "mini")
    queries = {o: toy_query(ds.model(o), cfg) for o in ds.obj_ids}
    n_skipped = n_run = 0
    for (scene_id, im_id), ik in run.results[0].image_keys.items():
        cands = reg.spec("candidates").result.from_arrays(cache.arrays(ik.candidates))
        values = {"depth_mm": ds.depth_mm(scene_id, im_id), "K": ds.camera(scene_id, im_id).K, "cfg": cfg}
        per_cand = []
        for ck, c in zip(ik.cands, cands.candidates):
            res, secs, why = run_candidate(reg, {**values, "candidate": c, "query": queries[c.obj_id]}, cfg)
            meta = run.metas[ck.target_features]
            if meta.get("skipped"):
                assert why and meta["skipped"].startswith(why) and set(secs) == {"target_features"}
                n_skipped += 1
                per_cand.append(None)
                continue
            n_run += 1
            assert list(res) == ["target_features", "matching", "refinement", "echo"] and why == ""
            for stage in res:
                stored = cache.arrays(ck.key(stage))
                assert {k: v.tolist() for k, v in res[stage].to_arrays().items()} == \
                    {k: v.tolist() for k, v in stored.items()}
            per_cand.append(res["refinement"])
        final, _ = run_image(reg, {"candidates": cands, "cfg": cfg}, {"refinement": per_cand}, cfg)
        if per_cand and all(p is None for p in per_cand):
            continue
        stored = cache.arrays(ik.final)
        assert {k: v.tolist() for k, v in final["nms"].to_arrays().items()} == {k: v.tolist() for k, v in stored.items()}
    assert n_skipped > 0 and n_run > 0


def test_a_skipping_stage_ends_the_chain_in_memory():
    def fail(cfg):
        raise ValueError("no valid depth")

    reg = REGISTRY.replacing("target_features", fn=fail, needs=("cfg",))
    res, secs, why = run_candidate(reg, {"cfg": _cfg()}, _cfg())
    assert res == {} and list(secs) == ["target_features"] and why == "ValueError: no valid depth"
    assert Skipped(why) == Skipped("ValueError: no valid depth")
    with pytest.raises(KeyError, match="no value for the named input 'depth_mm'"):
        run_candidate(REGISTRY.replacing("target_features", needs=("depth_mm",)), {}, _cfg())
