"""Several datasets in one DAG (``bench --datasets``): the leaderboard row equals each dataset's own bench.

The stand-in stages (toy_stages) on three mini datasets: two with GT, one without (submission only),
two configs, two ensembles; the real evaluation scores their CSVs.
"""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
from toy_stages import TOY_REGISTRY, add_mini_gt, make_mini_dataset

from bopbench.pipelines.config import build_config
from bopbench.pipelines.leaderboard import leaderboard_table, run_leaderboard
from bopbench.pipelines.run import RunOptions, run_benchmark
from bopbench.reports.leaderboard import SUBMISSION_ONLY, format_leaderboard, leaderboard_json

ENSEMBLES = [("sa",), ("sa", "sb")]


@pytest.fixture(scope="module")
def three_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("bop3")
    make_mini_dataset(root, n_images=5, name="mini")
    make_mini_dataset(root, n_images=4, name="minib")
    make_mini_dataset(root, n_images=3, name="minic")
    add_mini_gt(root, "mini", {(1, 1), (2, 1)})
    add_mini_gt(root, "minib", {(1, 1), (1, 2), (3, 2)})
    (root / "minic" / "test" / "000001" / "scene_gt.json").unlink()  # shipped without test GT
    return root


def _opts(root: Path, d: Path, dataset: str, cfg, **kw) -> RunOptions:
    return RunOptions(dataset=dataset, bop_root=root, ensembles=ENSEMBLES, cfg=cfg, config_label=cfg.name,
                      out_dir=d / "out", cache_dir=d / "cache", registry=TOY_REGISTRY, metrics=("mssd", "mspd"),
                      bootstrap=40, track=False, progress=False, threads=2, **kw)


def _configs():
    base = build_config()
    return [base, dataclasses.replace(build_config("freezev2", ["matching.k=3"]), name="k3")]


@pytest.fixture(scope="module")
def board(three_root, tmp_path_factory):
    d = tmp_path_factory.mktemp("board")
    jobs = [_opts(three_root, d, ds, cfg) for cfg in _configs() for ds in ("mini", "minib", "minic")]
    return run_leaderboard(jobs)


def test_union_runs_every_phase_once_for_all_datasets(board):
    assert not board.errors
    assert len(board.runs) == 6
    # ingestion, query caching, online: each phase is one graph over the six drivers
    assert [r.drivers for r in board.rounds] == [6, 6, 6]
    assert all(r.nodes > 0 for r in board.rounds)


def test_table_equals_each_datasets_own_bench(board, three_root, tmp_path):
    table = leaderboard_table(board)
    assert table.datasets == ("mini", "minib", "minic")
    assert table.with_gt == ("mini", "minib") and table.submission_only == ("minic",)
    assert len(table.rows) == 4  # 2 configs x 2 ensembles
    own = {}
    for cfg in _configs():
        for ds in ("mini", "minib"):
            run = run_benchmark(_opts(three_root, tmp_path / f"{ds}-{cfg.name}", ds, cfg))
            for r in run.results:
                own[(cfg.name, r.label, ds)] = (r.metrics["AR"], r.metrics["AR_ci_low"], r.metrics["AR_ci_high"],
                                                r.metrics["mean_time"])
    for row in table.rows:
        for ds, score, ci in zip(table.datasets, row.scores, row.intervals):
            if ds == "minic":
                assert score is None and ci is None
                continue
            ar, lo, hi, _ = own[(row.config, row.ensemble, ds)]
            assert score == ar and ci == (lo, hi)
        assert row.mean == pytest.approx(np.mean([own[(row.config, row.ensemble, d)][0] for d in ("mini", "minib")]),
                                         abs=1e-15)
    assert any(r.scores[0] != r.scores[1] for r in table.rows)  # the datasets really differ


def test_submission_only_dataset_has_its_csv_and_no_score(board):
    run = board.runs[("minic", "freezev2")]
    assert run.eval_skipped and "no ground truth" in run.eval_skipped
    assert all(r.csv_path.is_file() and r.evaluation is None for r in run.results)
    text = format_leaderboard(leaderboard_table(board))
    assert SUBMISSION_ONLY in text and "mean AR (mini, minib)" in text


def test_time_per_image_is_the_mean_over_the_rows_datasets(board):
    table = leaderboard_table(board)
    for row in table.rows:
        times = [next(r.metrics["mean_time"] for r in board.runs[(ds, row.config)].results if r.label == row.ensemble)
                 for ds in table.datasets]
        assert row.sec_per_image == pytest.approx(np.mean(times))


def test_a_failing_dataset_is_recorded_and_the_others_finish(three_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(three_root, root)
    shutil.rmtree(root / "minib" / "detections" / "sb")  # ensemble sa+sb cannot run on minib
    cfg = build_config()
    res = run_leaderboard([_opts(root, tmp_path, ds, cfg, evaluate=False) for ds in ("mini", "minib")])
    assert set(res.runs) == {("mini", "freezev2")}
    assert "sb" in res.errors[("minib", "freezev2")]
    table = leaderboard_table(res)  # a dataset that failed is missing (a dash), not "submission only"
    assert table.datasets == ("mini", "minib") and table.submission_only == ()
    assert all(r.mean is None and r.sec_per_image is None for r in table.rows)


def test_datasets_argument():
    from bopbench.core.errors import ConfigError
    from bopbench.pipelines.bench_datasets import parse_datasets

    assert parse_datasets("core") == ["lmo", "tless", "tudl", "icbin", "itodd", "hb", "ycbv"]
    assert parse_datasets("lmo, tless,lmo") == ["lmo", "tless"]
    assert parse_datasets("hopev2,core")[:2] == ["hopev2", "lmo"]
    with pytest.raises(ConfigError, match="no dataset named"):
        parse_datasets(" , ")


def test_bench_datasets_refuses_before_anything_runs(three_root, tmp_path, capsys):
    from bopbench.pipelines.cli import main

    args = ["bench", "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache"), "--no-track"]
    assert main([*args, "--datasets", "mini,nothere", "--bop-root", str(three_root)]) == 2
    err = capsys.readouterr().err
    assert "not found under" in err and "nothere" in err
    assert main([*args, "--datasets", "mini", "--synth-like", "--synth-root", str(tmp_path / "s")]) == 2
    assert "no synthetic stand-in for mini" in capsys.readouterr().err
    assert not (tmp_path / "out").exists() and not (tmp_path / "s").exists()


def test_mean_interval_resamples_each_dataset_on_its_own(board):
    from bopbench.core.run_record import MATCHES_FILE
    from bopbench.evaluation.bootstrap import BootstrapSettings, dataset_seed_offset, percentile_interval, score_draws
    from bopbench.evaluation.image_matches import load_matches

    table = leaderboard_table(board)
    settings = BootstrapSettings(40, 0)
    for row in table.rows:
        draws = []
        for ds in table.with_gt:  # each dataset on its own seed offset
            res = next(r for r in board.runs[(ds, row.config)].results if r.label == row.ensemble)
            draws.append(score_draws(load_matches(res.out_dir / MATCHES_FILE), "AR", settings,
                                     seed_offset=dataset_seed_offset(ds))[1])
        want = percentile_interval((draws[0] + draws[1]) / 2)
        assert row.mean_interval == pytest.approx(want, abs=1e-15)
        assert row.mean_interval[0] <= row.mean <= row.mean_interval[1]
    text = format_leaderboard(table)
    lo, hi = table.rows[0].mean_interval
    assert f"{table.rows[0].mean:.3f} [{lo:.3f}, {hi:.3f}]" in text
    assert leaderboard_json(table)["rows"][0]["mean_interval"] == [lo, hi]
