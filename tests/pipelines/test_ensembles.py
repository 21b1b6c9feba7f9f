"""Every ensemble: a bench runs every non-empty subset of its segmenters (2^K - 1), capped above
MAX_ENSEMBLE_SEGMENTERS; the unions reuse their members' nodes and cost only their NMS."""
from __future__ import annotations

import itertools
from types import SimpleNamespace

import pytest
from pipelines_helpers import FAST, copy_cache, ran

from bopbench.core.errors import ConfigError
from bopbench.pipelines import run as run_mod
from bopbench.pipelines.cli import _bench_ensembles, main
from bopbench.pipelines.run import MAX_ENSEMBLE_SEGMENTERS, every_ensemble, parse_ensembles


class TestEveryEnsemble:
    def test_three_segmenters_give_seven_subsets_singles_first(self):
        ens, note = every_ensemble(("a", "b", "c"))
        assert note is None
        assert ens == [("a",), ("b",), ("c",), ("a", "b"), ("a", "c"), ("b", "c"), ("a", "b", "c")]

    @pytest.mark.parametrize("k", [1, 2, 4, MAX_ENSEMBLE_SEGMENTERS])
    def test_count_is_two_to_the_k_minus_one(self, k):
        names = tuple(f"s{i}" for i in range(k))
        ens, note = every_ensemble(names)
        assert note is None and len(ens) == 2 ** k - 1 == len(set(ens))
        assert set(ens) == {c for n in range(1, k + 1) for c in itertools.combinations(names, n)}

    def test_cap_keeps_singles_and_union_with_a_message(self):
        names = tuple(f"s{i}" for i in range(MAX_ENSEMBLE_SEGMENTERS + 1))
        ens, note = every_ensemble(names)
        assert ens == [(s,) for s in names] + [names]
        assert "--all-ensembles" in note and str(2 ** len(names) - 1) in note
        ens_all, note_all = every_ensemble(names, all_ensembles=True)
        assert note_all is None and len(ens_all) == 2 ** len(names) - 1

    def test_repeated_name_counts_once(self):
        assert every_ensemble(("a", "b", "a"))[0] == [("a",), ("b",), ("a", "b")]


def _args(**kw):
    base = dict(dataset="synth", ensembles=None, segmentation=None, all_ensembles=False)
    base.update(kw)
    return SimpleNamespace(**base)


def test_bench_selection_default_segmentation_and_explicit_list(capsys):
    assert len(_bench_ensembles(_args(), ("tight", "bloated", "noisy"))) == 7
    assert _bench_ensembles(_args(segmentation="cnos,sam6d"), None) == [("cnos",), ("sam6d",), ("cnos", "sam6d")]
    assert _bench_ensembles(_args(ensembles="a;a,b"), ("x", "y", "z")) == parse_ensembles(None, "a;a,b")
    six = ",".join(f"s{i}" for i in range(6))
    assert len(_bench_ensembles(_args(segmentation=six), None)) == 7
    assert "--all-ensembles" in capsys.readouterr().err
    assert len(_bench_ensembles(_args(segmentation=six, all_ensembles=True), None)) == 63
    with pytest.raises(ConfigError, match="--segmentation"):
        _bench_ensembles(_args(dataset="tless"), None)


@pytest.mark.timeout(400)
def test_default_bench_runs_seven_ensembles_and_unions_cost_only_nms(real_ref, synth_default, tmp_path, capsys,
                                                                      monkeypatch):
    """`make bench`'s default path (synthetic dataset, segmenters tight, bloated, noisy; tiny preset,
    one image): after the three singles ran, the default bench runs all 7 ensembles and computes
    only the NMS of the 4 unions; every mask node of a union is one of its members' (cache hits)."""
    runs = []
    real = run_mod.run_benchmark
    monkeypatch.setattr(run_mod, "run_benchmark",
                        lambda opts, tracker=None: runs.append(real(opts, tracker)) or runs[-1])
    cache = copy_cache(real_ref.opts.cache_dir, tmp_path / "cache")  # same dataset bytes: same keys
    common = ["--synth-root", str(synth_default), "--synth-preset", "tiny", "--limit-images", "1",
              "--metrics", "mssd,mspd", "--config", "freezev2", "--set", *FAST, "--no-progress", "--no-report",
              "--out", str(tmp_path / "out"), "--cache", str(cache)]
    assert main(["bench", "--ensembles", "tight;bloated;noisy", *common]) == 0
    singles = runs[-1]
    assert main(["bench", *common]) == 0
    out = capsys.readouterr().out
    assert "generating the synthetic dataset" not in out  # the session's copy is current
    full = runs[-1]
    labels = [r.label for r in full.results]
    assert labels == ["tight", "bloated", "noisy", "tight+bloated", "tight+noisy", "bloated+noisy",
                      "tight+bloated+noisy"]
    lines = out.splitlines()
    head = max(i for i, ln in enumerate(lines) if ln.startswith("ensemble") and "FPS" in ln)
    assert [ln.split()[0] for ln in lines[head + 2:head + 9]] == labels

    by_label = {r.label: r for r in full.results}
    computed = ran(full)
    unions = [r for r in full.results if len(r.ensemble) > 1]
    # the second bench computed the unions' NMS (one image each) and nothing else; tight+bloated's
    # was in the cache already (the cache comes from a run of tight and tight+bloated)
    assert set(computed) == {"nms"}, computed
    new_unions = [r for r in unions if r.label != "tight+bloated"]
    assert set(computed["nms"]) == {k for r in new_unions for k in r.node_keys("nms")}
    assert len(computed["nms"]) == len(new_unions) == 3
    assert all(full.metas[k].get("cached") for k in by_label["tight+bloated"].node_keys("nms"))
    for r in unions:
        for stage in ("target_features", "matching", "refinement"):
            members = set().union(*(by_label[s].node_keys(stage) for s in r.ensemble))
            assert r.node_keys(stage) and r.node_keys(stage) == members, (r.label, stage)
            assert all(full.metas[k].get("cached") for k in r.node_keys(stage))
    # the singles of the second bench are the first bench's, read back from the cache
    for r in singles.results:
        assert by_label[r.label].metrics["cache_misses"] == 0 and by_label[r.label].metrics["cache_hits"] > 0
