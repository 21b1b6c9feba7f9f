"""``bopbench bench --dataset NAME`` end to end on every dataset layout, offline.

Each dataset is the tiny synthetic one written in NAME's shipped layout (``like_root`` in
tests/conftest.py). Per NAME: the bench of ``oracle``, ``tight`` and their union on one image,
then the CSVs (named as the toolkit's ``parse_result_filename`` reads them), the evaluation where
the split has GT (one clear line where it has none: HB as shipped) and the tracked runs.
The models, hence the query caches, are equal in every layout: one cache serves them all.
Also: segmenters found without ``--segmentation``; failures of one image stay that image's;
a configuration mismatch stops the run at once; ``BOP_PATH`` and the dataset-root option.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from pipelines_helpers import FAST

from bopbench.datasets.layouts import LIKE_NAMES
from bopbench.datasets.results import read_results_csv
from bopbench.pipelines.cli import build_parser, default_bop_root, main

NO_GT = ("hb",)  # like_root's HB ships without test GT
ENSEMBLES = ("oracle", "tight", "oracle+tight")


def toolkit_parse_result_filename(name: str) -> tuple[str, str, str, str | None]:
    """(method, dataset, split, split_type) as bop_toolkit_lib.inout.parse_result_filename reads
    ``{method}_{dataset}-{split}[-{split_type}][_{id}].{ext}`` (written out from its rules)."""
    result_name = name.split(".")[0]
    info = result_name.split("_")
    method, ds_info = info[0], info[1].split("-")
    return method, ds_info[0], ds_info[1], ds_info[2] if len(ds_info) > 2 else None


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """One cache (models are equal in every layout) and one MLflow store for the module."""
    d = tmp_path_factory.mktemp("layouts_e2e")
    return {"cache": d / "cache", "uri": f"sqlite:///{d / 'mlflow.db'}", "out": d / "out"}


def _bench(root, name, shared, *extra, segmentation="oracle,tight", limit=1):
    args = ["bench", "--dataset", name, "--bop-root", str(root), "--config", "freezev2-fast", "--set", *FAST,
            "--limit-images", str(limit), "--out", str(shared["out"] / name), "--cache", str(shared["cache"]),
            "--tracking-uri", shared["uri"], "--experiment", name, "--no-progress", "--no-report", *extra]
    if segmentation:
        args += ["--segmentation", segmentation]
    return main(args)


def _children(uri, experiment):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id])
    return [r for r in runs if r.data.tags.get("bopbench.role") == "child"]


@pytest.mark.timeout(600)
@pytest.mark.parametrize("name", LIKE_NAMES)
def test_bench_every_layout(like_root, shared, name, capsys):
    assert _bench(like_root, name, shared) == 0
    out = capsys.readouterr().out
    csvs = sorted((shared["out"] / name / name).rglob("*.csv"))
    assert len(csvs) == len(ENSEMBLES), csvs
    for csv in csvs:
        method, dataset, split, split_type = toolkit_parse_result_filename(csv.name)
        assert (dataset, split, split_type) == (name, "test", None) and method.startswith("freezev2-fast")
        rows = read_results_csv(csv)
        assert rows and {(e.scene_id, e.im_id) for e in rows} == {(1, 0)}
        evaluation = csv.parent / "evaluation.json"
        if name in NO_GT:
            assert not evaluation.exists()
        else:
            ev = json.loads(evaluation.read_text())
            # BOP19: AR is the mean of AR_VSD, AR_MSSD and AR_MSPD (VSD with this layout's delta)
            assert ev["AR"] == pytest.approx((ev["AR_VSD"] + ev["AR_MSSD"] + ev["AR_MSPD"]) / 3, abs=1e-12)
    skipped = [ln for ln in out.splitlines() if ln.startswith("evaluation skipped")]
    if name in NO_GT:
        assert len(skipped) == 1 and "no ground truth" in skipped[0] and "scene_gt.json" in skipped[0]
    else:
        assert skipped == []
    children = _children(shared["uri"], name)
    assert sorted(r.data.tags["ensemble"] for r in children) == sorted(ENSEMBLES)
    for r in children:
        assert r.data.metrics["n_estimates"] > 0 and r.data.tags["dataset"] == name
        assert ("AR" in r.data.metrics) == (name not in NO_GT)
    if name not in NO_GT:  # the oracle's masks give real poses (not only a number in range)
        # measured 2026-12-18 (image (1, 0), FAST settings): AR 0.627 (ITODD, gray) to 1.0 (HANDAL), 0.8 for
        # most; the image has 5 targets, one of them lost costs 0.2: the floor allows that below ITODD's
        oracle = next(r for r in children if r.data.tags["ensemble"] == "oracle")
        assert oracle.data.metrics["AR"] >= 0.4


@pytest.mark.timeout(300)
def test_report_of_a_run_without_gt_shows_dashes(like_root, shared, tmp_path):
    from bopbench.reports.build import build_report

    if not (_has_experiment(shared["uri"], "hb") and _children(shared["uri"], "hb")):
        assert _bench(like_root, "hb", shared) == 0
    page = build_report(shared["uri"], "hb", out_dir=tmp_path / "report", dataset_root=like_root, n_overlays=1)
    html = page.read_text()
    assert "oracle+tight" in html and "<th>hb</th>" in html
    assert "\u2014" in html  # the runs are there, their scores shown as dashes


def _has_experiment(uri, name):
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=uri).get_experiment_by_name(name) is not None


def _lmo_with_two_segmenters(like_root: Path, root: Path) -> Path:
    """A BOP_ROOT holding the lmo-like dataset and the detections of oracle and tight only."""
    shutil.copytree(like_root / "lmo", root / "lmo")
    for seg in ("oracle", "tight"):
        shutil.copytree(like_root / "detections" / seg, root / "detections" / seg)
    return root


@pytest.mark.timeout(300)
def test_segmenters_found_without_segmentation(like_root, shared, tmp_path, capsys):
    root = _lmo_with_two_segmenters(like_root, tmp_path / "bop")
    assert _bench(root, "lmo", shared, segmentation=None) == 0
    out = capsys.readouterr().out
    assert "found detections of 2 segmenter(s) for lmo: oracle (" in out and "; tight (" in out
    assert "ensembles oracle, tight, oracle+tight" in out

    shutil.rmtree(root / "detections")
    assert _bench(root, "lmo", shared, segmentation=None) == 2
    err = capsys.readouterr().err
    assert "no detections file found" in err and str(root / "detections") in err and "*_lmo-test*.json" in err


@pytest.mark.timeout(300)
def test_run_finds_the_segmenters_and_runs_each_alone(like_root, shared, tmp_path, capsys):
    root = _lmo_with_two_segmenters(like_root, tmp_path / "bop")
    args = ["run", "--dataset", "lmo", "--bop-root", str(root), "--config", "freezev2-fast", "--set", *FAST,
            "--limit-images", "1", "--metrics", "mssd,mspd", "--no-track", "--no-progress",
            "--out", str(tmp_path / "out"), "--cache", str(shared["cache"])]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "run: found detections of 2 segmenter(s) for lmo: oracle (" in out
    assert sorted(p.name for p in (tmp_path / "out").rglob("*.csv")) == [
        "freezev2-fast-oracle_lmo-test.csv", "freezev2-fast-tight_lmo-test.csv"]  # each alone, no union

    shutil.rmtree(root / "detections")
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "run --dataset lmo: no detections file found" in err and "*_lmo-test*.json" in err


@pytest.mark.timeout(300)
def test_bad_images_fail_alone(like_root, shared, tmp_path, capsys):
    """A missing depth file and an undecodable rgb file: those images' failures, the third goes on."""
    root = tmp_path / "bop"
    shutil.copytree(like_root / "tless", root / "tless")
    shutil.copytree(like_root / "detections" / "oracle", root / "detections" / "oracle")
    from bopbench.datasets.bop import BopDataset

    ds = BopDataset.open(root, "tless")
    ds.depth_file(1, 1).unlink()
    ds.image_file(1, 2).write_bytes(b"not a png")
    rc = main(["run", "--dataset", "tless", "--bop-root", str(root), "--segmentation", "oracle", "--config",
               "freezev2-fast", "--set", *FAST, "--limit-images", "3", "--metrics", "mssd,mspd", "--no-track",
               "--no-progress", "--out", str(tmp_path / "out"), "--cache", str(shared["cache"])])
    assert rc == 1
    err = capsys.readouterr().err
    assert "2 of 3 images failed" in err and "exit 1" in err
    out_dir = next((tmp_path / "out").rglob("failures.json")).parent
    failures = json.loads((out_dir / "failures.json").read_text())
    assert sorted(failures) == ["1/1", "1/2"]
    assert "image file not found" in failures["1/1"] and "depth" in failures["1/1"]
    assert "cannot decode image" in failures["1/2"]
    rows = read_results_csv(next(out_dir.glob("*.csv")))
    assert {(e.scene_id, e.im_id) for e in rows} == {(1, 0)}
    assert json.loads((out_dir / "evaluation.json").read_text())["AR"] > 0


@pytest.mark.parametrize("sets, says", [
    (["query.vis_rotations=1", "target.vis_rotations=4"], "query.vis_rotations = 1 but target.vis_rotations = 4"),
    (["target.photometric=standardize"], "query.photometric = 'none' but target.photometric = 'standardize'"),
])
def test_config_mismatch_stops_at_once(like_root, tmp_path, capsys, sets, says):
    rc = main(["run", "--dataset", "lmo", "--bop-root", str(like_root), "--segmentation", "oracle", "--set",
               *sets, "--no-track", "--no-progress",
               "--out", str(tmp_path / "out"), "--cache", str(tmp_path / "cache")])
    assert rc == 2
    err = capsys.readouterr().err
    assert says in err
    assert not (tmp_path / "cache").exists() and not (tmp_path / "out").exists()


def test_models_option_changes_the_query_models(like_root, shared, tmp_path):
    from bopbench.datasets.bop import BopDataset
    from bopbench.pipelines import dag
    from bopbench.pipelines.config import build_config

    cfg = build_config("freezev2-fast", FAST)
    cad, reconst = BopDataset.open(like_root, "tless"), BopDataset.open(like_root, "tless", models="reconst")
    assert dag.query_key(cad, 1, cfg) != dag.query_key(reconst, 1, cfg)
    assert dag.query_key(cad, 1, cfg) == dag.query_key(BopDataset.open(like_root, "lmo"), 1, cfg)  # same models
    a = build_parser().parse_args(["run", "--dataset", "tless", "--segmentation", "x", "--models", "reconst"])
    assert a.models == "reconst"


def test_dataset_root_option_and_bop_path(monkeypatch, tmp_path):
    monkeypatch.delenv("BOP_ROOT", raising=False)
    monkeypatch.setenv("BOP_PATH", str(tmp_path / "toolkit"))
    assert default_bop_root() == tmp_path / "toolkit"
    monkeypatch.setenv("BOP_ROOT", str(tmp_path / "ours"))
    assert default_bop_root() == tmp_path / "ours"  # BOP_ROOT first
    monkeypatch.delenv("BOP_ROOT")
    p = build_parser()
    for cmd, extra, dest in (("run", ["--dataset", "x", "--segmentation", "a"], "bop_root"),
                             ("bench", [], "bop_root"), ("info", ["--dataset", "x"], "bop_root"),
                             ("eval", ["--dataset", "x", "--results", "r.csv"], "dataset_root"),
                             ("report", [], "dataset_root")):
        for spelling in ("--bop-root", "--dataset-root"):
            assert getattr(p.parse_args([cmd, *extra, spelling, "/d"]), dest) == type(tmp_path)("/d"), (cmd, spelling)
        if cmd != "report":  # the report's default is the run's own root
            assert getattr(p.parse_args([cmd, *extra]), dest) == tmp_path / "toolkit", cmd


def test_synth_like_refuses_what_it_cannot_write(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path), "--like", "hot3d", "--preset", "tiny"]) == 2
    assert "dataset 'hot3d': not supported yet" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path), "--like", "tlesss", "--preset", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "synth --like 'tlesss': unknown; known datasets: lmo, tless" in err and not any(tmp_path.iterdir())
    a = build_parser().parse_args(["synth", "--out", "x", "--like", "itodd", "--with-gt"])
    assert (a.like, a.with_gt) == ("itodd", True)
    assert build_parser().parse_args(["synth", "--out", "x", "--like", "hb"]).with_gt is None  # as shipped
