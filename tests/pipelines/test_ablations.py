"""The paper's ablations side by side: every row's preset differs from the tables' reference abl-ref
(freezev2 with one hypothesis per mask) exactly in the fields the paper's row names; the suite runs them on
one base; the report's table with paired intervals and verdicts."""
from __future__ import annotations

import pytest

from bopbench.core.errors import ConfigError
from bopbench.pipelines.config import config_flat, load_preset
from bopbench.pipelines.suites import SUITES, preset_changes, suite_configs, suite_presets
from bopbench.reports.paper_ablations import DATASETS, REFERENCE_PRESET, REFERENCE_ROW, ROWS, row_of


@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.preset)
def test_each_preset_changes_exactly_the_fields_its_paper_row_names(row):
    assert preset_changes(row.preset, REFERENCE_PRESET) == row.fields
    assert load_preset(row.preset).name == row.preset


def test_the_rows_rank_one_hypothesis_per_mask():
    # the paper's alpha, beta, gamma rank poses across masks (L525, L878): no row chooses among hypotheses
    assert preset_changes(REFERENCE_PRESET) == {"matching.n_hypotheses": 1}
    assert all(load_preset(r.preset).matching.n_hypotheses == 1 for r in ROWS)


@pytest.mark.parametrize("row", ROWS, ids=lambda r: r.preset)
def test_reference_numbers_are_consistent(row):
    assert len(row.ar) == len(DATASETS)
    # a transcription check: the printed mean is the mean of the five values, rounded to 0.1, except
    # Table 4 rows 1 and 7, whose printed means (71.9, 74.7) are 0.12 off their values' (71.78, 74.82)
    tol = 0.13 if (row.table, row.row) in ((4, 1), (4, 7)) else 0.051
    assert row.mean_ar == pytest.approx(sum(row.ar) / len(row.ar), abs=tol)
    assert (row.seconds is not None) == (row.table == 5 or row is REFERENCE_ROW)


def test_ablation_suite_is_the_paper_rows_reference_first():
    assert SUITES["ablations"][0] == "abl-ref"
    assert sorted(SUITES["ablations"]) == sorted(r.preset for r in ROWS)
    assert all(row_of(p) is not None for p in SUITES["ablations"])


def test_suite_on_another_base_applies_each_rows_changes_to_it():
    cfgs = suite_configs(list(SUITES["ablations"]), "freezev2-fast", ["matching.ransac_iterations=300"], None)
    base = config_flat(load_preset("freezev2-fast"))
    base["matching.ransac_iterations"] = 300
    base["matching.n_hypotheses"] = 1  # the reference abl-ref's change to freezev2
    for preset, cfg in zip(SUITES["ablations"], cfgs):
        assert cfg.name == f"{preset}@freezev2-fast"
        flat = config_flat(cfg)
        changed = {k: v for k, v in flat.items() if k != "name" and base.get(k) != v}
        assert changed == row_of(preset).fields
    # on freezev2 itself: the presets as shipped
    plain = suite_configs(["freezev2", "abl-k1"], None, None, "detection")
    assert [c.name for c in plain] == ["freezev2", "abl-k1"] and plain[1].matching.k == 1
    assert all(c.task == "detection" for c in plain)


def test_suite_selection_errors():
    assert suite_presets("freezev2, abl-k1", None) == ["freezev2", "abl-k1"]
    assert suite_presets(None, None) == []
    with pytest.raises(ConfigError, match="one or the other"):
        suite_presets("freezev2", "ablations")
    with pytest.raises(ConfigError, match="known suites: ablations, deviations"):
        suite_presets(None, "nope")
    with pytest.raises(ConfigError, match="twice"):
        suite_presets("abl-k1,abl-k1", None)
    with pytest.raises(ConfigError, match="no such preset"):
        suite_configs(["abl-nope"], None, None, None)


def _rec(config, ar=None, ci=None, t=1.0, **params):
    from bopbench.reports.runs import RunRecord

    base = {"matching.k": "10", "refinement.gamma": "1.0", "ingestion.extra_masks": "1", "version.torch": "x",
            "dataset_root": "/d"}
    base.update(params)
    metrics = {"mean_time": t} | ({"AR": ar} if ar is not None else {})
    if ci:
        metrics |= {"AR_ci_low": ci[0], "AR_ci_high": ci[1]}
    return RunRecord(run_id=f"{abs(hash(config)):032x}"[:32], run_name=config, dataset="synth", ensemble="a+b",
                     config=config, task="localization", metrics=metrics, params=base, tags={})


def _matches(hits):
    """BOP19 matching results of one object, one target per image, MSSD only: the target of image i is matched at
    hits[i] of the 10 thresholds (so AR = mean(hits) / 10)."""
    import numpy as np

    from bopbench.evaluation.image_matches import Bop19Matches

    n = len(hits)
    tp = np.zeros((n, 1, 10), np.int64)
    for i, h in enumerate(hits):
        tp[i, 0, :h] = 1
    return Bop19Matches("synth", np.stack([np.zeros(n, np.int64), np.arange(n)], 1), np.array([1]),
                        np.ones((n, 1), np.int64), {"mssd": tp}, ("mssd",))


def test_report_table_rows_changes_paired_intervals_and_verdicts():
    from bopbench.reports.ablations import ablation_tables, ablations_html

    runs = [_rec("abl-ref@freezev2-fast", 0.60, (0.55, 0.65), 1.0),
            _rec("abl-k1@freezev2-fast", 0.58, None, 0.9, **{"matching.k": "1"}),          # paper: -0.7
            _rec("abl-m-n2@freezev2-fast", 0.59, (0.5, 0.7), 1.2, **{"ingestion.extra_masks": "2"}),  # paper +0.2
            _rec("abl-score-a1b1g0@freezev2-fast", 0.60, None, 1.0, **{"refinement.gamma": "0.0"}),  # paper -0.7
            _rec("abl-m-n@freezev2-fast", 0.61, None, 1.0, **{"ingestion.extra_masks": "0"}),  # paper -1.7
            _rec("freezev2-fast", 0.7), _rec("abl-k1", 0.5)]  # another base, without its reference: no table
    ref = [6, 6, 6, 6, 6, 6, 6, 6, 6, 6, 6, 6]
    matches = {runs[0].run_id: _matches(ref),
               runs[1].run_id: _matches([h - 2 for h in ref]),  # lower on every image: beyond the noise
               runs[2].run_id: _matches([2, 10] * 6),  # the same mean, a large spread: within noise
               runs[4].run_id: _matches([h + 1 for h in ref]),  # higher everywhere, the paper: lower
               runs[3].run_id: _matches(ref)}  # the same on every image
    (t,) = ablation_tables(runs, matches)
    assert (t.dataset, t.ensemble, t.base, t.score_name) == ("synth", "a+b", "freezev2-fast", "AR")
    assert [r.config for r in t.rows] == ["abl-ref@freezev2-fast", "abl-score-a1b1g0@freezev2-fast",
                                          "abl-k1@freezev2-fast", "abl-m-n@freezev2-fast", "abl-m-n2@freezev2-fast"]
    r0, g0, k1, mn, m2 = t.rows
    assert r0.changed == () and r0.verdict is None and (r0.ci_low, r0.ci_high) == (0.55, 0.65)
    assert k1.changed == ("matching.k: 10 → 1",) and k1.delta == pytest.approx(-0.02)
    assert k1.paper_delta == pytest.approx(-0.007) and k1.ci_low is None
    assert k1.delta_high < 0 and k1.verdict == "agrees" and k1.agrees is True
    assert m2.delta_low < 0 < m2.delta_high and m2.verdict == "within noise" and m2.agrees is None
    assert mn.delta_low > 0 and mn.verdict == "opposite" and mn.agrees is False
    assert g0.delta == 0 and g0.verdict == "no change"
    no_pair = ablation_tables(runs, {k: v for k, v in matches.items() if k != runs[3].run_id})[0].rows[1]
    assert no_pair.delta_low is None and no_pair.verdict is None  # no matching results: no pairing
    page = ablations_html([t])
    assert page.count("<tr data-config=") == 5 and "[0.550, 0.650]" in page
    k1_row = page.split("data-config='abl-k1@freezev2-fast'>")[1].split("</tr>")[0]
    assert "—" in k1_row and "74.7" in k1_row and "-0.7" in k1_row and "agrees" in k1_row
    assert "no change" in page.split("data-config='abl-score-a1b1g0@freezev2-fast'>")[1].split("</tr>")[0]
    assert "1 agrees, 1 opposite, 1 within noise, 1 no change" in page
    assert ablation_tables(runs[5:]) == []


def test_report_deviation_table_verdicts_on_the_deviation():
    from bopbench.reports.ablations import ablations_html, deviation_tables

    runs = [_rec("freezev2", 0.60, (0.55, 0.65), 1.0),
            _rec("revert-hypotheses", 0.55, None, 0.8, **{"matching.k": "10"}),
            _rec("revert-all", 0.65, None, 0.7), _rec("revert-icp-corr", 0.60, None, 1.0),
            _rec("revert-all@freezev2-fast", 0.6)]  # its base was not run: no table
    ref = [6] * 12
    matches = {runs[0].run_id: _matches(ref), runs[1].run_id: _matches([h - 1 for h in ref]),
               runs[2].run_id: _matches([h + 1 for h in ref]), runs[3].run_id: _matches([2, 10] * 6)}
    (t,) = deviation_tables(runs, matches)
    assert t.kind == "deviations" and t.base == "freezev2"
    assert [r.config for r in t.rows] == ["freezev2", "revert-hypotheses", "revert-icp-corr", "revert-all"]
    assert [r.verdict for r in t.rows] == [None, "helps", "within noise", "hurts"]
    page = ablations_html([t])
    assert "deviations from the paper" in page and "paper AR" not in page and "1 helps, 1 hurts, 1 within noise" in page


@pytest.mark.timeout(400)
def test_bench_configs_side_by_side_one_parent_with_the_report(real_ref, synth_default, tmp_path, capsys):
    """`bench --configs abl-ref,abl-k1` (tiny synthetic preset, one image, the real stages): one parent
    run for the bench, a child per config, the report with the ablation table logged as the
    parent's artifact, the parent ending after its children."""
    from mlflow.tracking import MlflowClient
    from pipelines_helpers import FAST, copy_cache

    from bopbench.pipelines.cli import main

    cache = copy_cache(real_ref.opts.cache_dir, tmp_path / "cache")
    out = tmp_path / "out"
    rc = main(["bench", "--synth-root", str(synth_default), "--synth-preset", "tiny",
               "--limit-images", "1", "--metrics", "mssd,mspd", "--config", "freezev2", "--set", *FAST,
               "--configs", "abl-ref,abl-k1", "--ensembles", "tight", "--bootstrap", "100", "--no-progress",
               "--out", str(out), "--cache", str(cache)])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert "generating the synthetic dataset" not in text  # the session's copy is current
    c = MlflowClient(f"sqlite:///{(out / 'mlflow.db').resolve()}")
    runs = c.search_runs([c.get_experiment_by_name("bopbench").experiment_id])
    (parent,) = [r for r in runs if r.data.tags["bopbench.role"] == "parent"]
    children = {r.data.tags["config"]: r for r in runs if r.data.tags["bopbench.role"] == "child"}
    assert set(children) == {"abl-ref", "abl-k1"} and parent.data.tags["config"] == "abl-ref,abl-k1"
    assert parent.info.status == "FINISHED" and parent.data.metrics["n_children"] == 2
    assert all(ch.data.tags["mlflow.parentRunId"] == parent.info.run_id for ch in children.values())
    assert parent.info.end_time >= max(ch.info.end_time for ch in children.values())
    assert children["abl-k1"].data.params["matching.k"] == "1" and children["abl-ref"].data.params["matching.k"] == "10"
    arts = {a.path for a in c.list_artifacts(parent.info.run_id, "report")}
    assert "report/index.html" in arts and "report/figures" in arts
    page = (out / "report" / "index.html").read_text()
    assert "The paper&#x27;s ablations" in page or "The paper's ablations" in page
    assert "data-config='abl-k1'" in page and "matching.k: 10 → 1" in page and "T4 r7" in page
