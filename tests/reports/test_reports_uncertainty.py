"""The report's uncertainty: ensemble intervals, paired gains of unions, scatter error bars."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from reports_fixtures import CONFIGS, DATASETS, synthetic_matches

from bopbench.evaluation.bootstrap import (BootstrapSettings, dataset_seed_offset, paired_difference,
                                           percentile_interval, score_draws)
from bopbench.reports.ensembles import ensemble_stats, gains_html, stats_html, union_gains
from bopbench.reports.runs import RunRecord, download_matches, load_runs
from bopbench.reports.scatter import scatter_data, scatter_figure

SET = BootstrapSettings(n_boot=300)


def _record(dataset, ensemble, config, matches, k):
    from bopbench.evaluation.bootstrap import identity_weights, scores_of_weights

    ar = float(scores_of_weights(matches, identity_weights(matches.n_images))["AR"][0])
    return RunRecord(run_id=f"{k:032x}", run_name="", dataset=dataset, ensemble=ensemble, config=config,
                     task="localization", metrics={"AR": ar, "mean_time": 1.0, "fps": 1.0}, start_time=k)


def _runs(ensembles, datasets=("synth",), config="fast", make=synthetic_matches):
    runs, matches = [], {}
    for d in datasets:
        for e in ensembles:
            m = make(d, e, config, 0)
            r = _record(d, e, config, m, len(runs) + 1)
            runs.append(r)
            matches[r.run_id] = m
    return runs, matches


class TestEnsembleIntervals:
    def test_single_dataset_interval_is_the_bootstrap_of_its_images(self):
        runs, matches = _runs(("tight", "bloated", "tight+bloated"))
        for s in ensemble_stats(runs, matches, SET):
            (r,) = [r for r in runs if r.ensemble == s.ensemble]
            obs, draws = score_draws(matches[r.run_id], "AR", SET)  # one dataset: the run's own resamples
            assert s.mean_score == obs
            assert (s.ci_low, s.ci_high) == percentile_interval(draws, SET.level)
            assert s.ci_low <= s.mean_score <= s.ci_high

    def test_several_datasets_and_fallback_to_logged_interval(self):
        runs, matches = _runs(("tight",), datasets=DATASETS)
        (s,) = ensemble_stats(runs, matches, SET)
        assert s.datasets == tuple(sorted(DATASETS)) and s.ci_low < s.mean_score < s.ci_high
        # the mean of the datasets' independent draws (distinct seed offsets)
        by_ds = {r.dataset: r for r in runs}
        draws = np.mean([score_draws(matches[by_ds[d].run_id], "AR", SET, dataset_seed_offset(d))[1]
                         for d in sorted(DATASETS)], axis=0)
        assert (s.ci_low, s.ci_high) == percentile_interval(draws, SET.level)
        (none,) = ensemble_stats(runs, {}, SET)  # two datasets, no matching results: no interval
        assert none.ci_low is None
        one = [dataclasses.replace(runs[0], metrics={**runs[0].metrics, "AR_ci_low": 0.1, "AR_ci_high": 0.2})]
        (logged,) = ensemble_stats(one, {}, SET)
        assert (logged.ci_low, logged.ci_high) == (0.1, 0.2)
        assert "[0.100, 0.200]" in stats_html([logged])


class TestUnionGains:
    def test_paired_interval_equals_the_paired_bootstrap(self):
        runs, matches = _runs(("tight", "bloated", "tight+bloated"))
        (g,) = union_gains(runs, matches, SET)
        best = {r.ensemble: r for r in runs}[g.best_member]
        union = {r.ensemble: r for r in runs}["tight+bloated"]
        # one dataset: the same numbers as `bopbench compare` gives
        d = paired_difference(matches[union.run_id], matches[best.run_id], SET)[0]
        assert g.gain == pytest.approx(d.diff, abs=1e-15)
        assert (g.gain_low, g.gain_high) == pytest.approx((d.low, d.high), abs=1e-15)
        assert g.flip_fraction == pytest.approx(d.flip_fraction)
        # the fixture's union matches what either member matched: a gain beyond the noise
        assert g.gain > 0 and g.excludes_zero
        html = gains_html([g])
        assert f"{g.gain:+.3f}*" in html and "sig" in html and f"[{g.gain_low:+.3f}, {g.gain_high:+.3f}]" in html

    def test_union_equal_to_its_member_gains_exactly_zero(self):
        same = lambda d, e, c, s: synthetic_matches(d, "tight", c, s)  # noqa: E731 - every ensemble = tight
        runs, matches = _runs(("tight", "bloated", "tight+bloated"), make=same)
        (g,) = union_gains(runs, matches, SET)
        assert g.gain == 0.0 and g.gain_low == 0.0 and g.gain_high == 0.0 and not g.excludes_zero
        assert "*" not in gains_html([g]).split("<tbody>")[1].split("</tbody>")[0]

    def test_no_matches_no_interval(self):
        runs, _ = _runs(("tight", "bloated", "tight+bloated"))
        (g,) = union_gains(runs, {}, SET)
        assert g.gain is not None and g.gain_low is None and g.flip_fraction is None and not g.excludes_zero


class TestFromTheStore:
    def test_matches_artifacts_and_scatter_error_bars(self, logged, tmp_path):
        runs = load_runs(logged.uri, logged.experiment)
        got = download_matches(logged.uri, runs, tmp_path)
        assert set(got) == {r.run_id for r in runs}
        for r in runs:
            if "AR" in r.metrics:
                assert r.interval() == (logged.metrics[r.run_id]["AR_ci_low"], logged.metrics[r.run_id]["AR_ci_high"])
        data = scatter_data(runs)
        pts = [p for pan in data.panels for p in pan.points]
        assert pts and all(p.ci_low is not None and p.err_down >= 0 and p.err_up >= 0 for p in pts)
        fig = scatter_figure(data)
        bars = [t for t in fig.data if t.mode == "markers"]
        assert all(t.error_y.visible for t in bars)
        for t in bars:
            for y, up, rid in zip(t.y, t.error_y.array, t.customdata):
                assert y + up == pytest.approx(logged.metrics[rid]["AR_ci_high"])

    def test_report_page_has_gains_with_intervals(self, logged, report_dir):
        page = (report_dir / "index.html").read_text()
        assert "95% interval of the gain" in page and "Every ensemble" in page
        runs = load_runs(logged.uri, logged.experiment)
        gains = union_gains(runs, download_matches(logged.uri, runs, report_dir / "tmp-matches"))
        assert len(gains) == len(CONFIGS) and all(g.gain_low is not None for g in gains)
        for g in gains:
            assert f"[{g.gain_low:+.3f}, {g.gain_high:+.3f}]" in page
        assert np.all([g.gain_low <= g.gain <= g.gain_high for g in gains])
        runs_table = page[page.index('id="runs"'):]
        for rid, m in logged.metrics.items():
            if "AR_ci_low" in m:
                assert f"[{m['AR_ci_low']:.3f}, {m['AR_ci_high']:.3f}]" in runs_table
                assert f"{m['time_p90']:.3f}" in runs_table

    def test_leaderboard_mean_interval_is_the_ensembles_mean_over_datasets(self, logged, report_dir):
        """The report's leaderboard row and its ensembles section resample a mean over datasets alike."""
        from bopbench.reports.leaderboard import cells_from_runs, leaderboard

        runs = load_runs(logged.uri, logged.experiment)
        matches = download_matches(logged.uri, runs, report_dir / "tmp-matches-lb")
        loc = [r for r in runs if r.task == "localization"]
        table = leaderboard(cells_from_runs(loc, matches))
        stats = {(s.config, s.ensemble): s for s in ensemble_stats(loc, matches) if set(s.datasets) == set(table.with_gt)}
        checked = 0
        for row in table.rows:
            if row.mean is None or (row.config, row.ensemble) not in stats:
                continue
            st = stats[(row.config, row.ensemble)]
            assert row.mean == pytest.approx(st.mean_score, abs=1e-12)
            assert row.mean_interval == pytest.approx((st.ci_low, st.ci_high), abs=1e-12)
            checked += 1
        assert checked >= 2
        page = (report_dir / "index.html").read_text()
        lb = page[page.index('id="leaderboard"'):]
        lo, hi = table.rows[0].mean_interval
        assert f"[{lo:.3f}, {hi:.3f}]" in lb[:lb.index("</table>")]
