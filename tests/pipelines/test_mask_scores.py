"""Every run scores its masks (pipelines/mask_scores.py): the BOP22 segmentation AP of each
ensemble's ingested masks in evaluation.json, the tracked metrics and the table."""
from __future__ import annotations

import json

import pytest
from mlflow.tracking import MlflowClient

from bopbench.pipelines.run import results_table


def _seg(result):
    return json.loads((result.out_dir / "evaluation.json").read_text())["segmentation"]


def test_evaluation_json_holds_the_mask_scores(real_ref):
    by = {r.label: r for r in real_ref.run.results}
    alone, union = _seg(by["tight"]), _seg(by["tight+bloated"])
    for seg in (alone, union):
        assert 0.0 <= seg["segAP"] <= 1.0 and 0.0 <= seg["boxAP"] <= 1.0
        assert seg["segAP_ci_low"] <= seg["segAP"] <= seg["segAP_ci_high"]
    # a union's share of one segmenter = that segmenter's masks alone (the same candidates)
    assert union["per_segmenter"]["tight"]["segAP"] == alone["segAP"]
    assert union["per_segmenter"]["tight"]["per_object"] == alone["per_object"]
    assert union["n_masks"] == sum(s["n_masks"] for s in union["per_segmenter"].values())
    valid = [v["segAP"] for v in alone["per_object"].values() if v["segAP"] >= 0]
    assert alone["segAP"] == pytest.approx(sum(valid) / len(valid))  # AP = mean of the objects' APs


def test_tracked_and_tabled(real_ref):
    c = MlflowClient(real_ref.uri)
    by = {r.label: r for r in real_ref.run.results}
    for r in real_ref.run.results:
        m = c.get_run(r.run_id).data.metrics
        seg = _seg(r)
        assert m["segAP"] == pytest.approx(seg["segAP"]) and m["boxAP"] == pytest.approx(seg["boxAP"])
        assert all(f"segAP_obj_{o}" in m for o in seg["per_object"])
    assert c.get_run(by["tight+bloated"].run_id).data.metrics["segAP_bloated"] == pytest.approx(
        _seg(by["tight+bloated"])["per_segmenter"]["bloated"]["segAP"])
    head, _, *rows = results_table(real_ref.run).splitlines()
    col = head.split().index("segAP")
    assert [float(r.split()[col]) for r in rows[:2]] == [round(_seg(by[lab])["segAP"], 3) for lab in ("tight", "tight+bloated")]


def test_compare_shows_both_segap(real_ref, capsys):
    from bopbench.pipelines.cli import main

    by = {r.label: r for r in real_ref.run.results}
    code = main(["compare", str(by["tight+bloated"].out_dir), str(by["tight"].out_dir), "--bootstrap", "20",
                 "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["segAP"]["a"]["segAP"] == _seg(by["tight+bloated"])["segAP"]
    assert out["segAP"]["b"]["segAP"] == _seg(by["tight"])["segAP"]


def test_loss_classes_add_up_to_the_targets(real_ref):
    from bopbench.evaluation.image_matches import load_matches
    from bopbench.evaluation.loss_classes import CLASSES, ensemble_gain

    by = {}
    for r in real_ref.run.results:
        loss = by[r.label] = json.loads((r.out_dir / "evaluation.json").read_text())["loss_classes"]
        n = int(load_matches(r.out_dir / "matches.npz").n_targets.sum())
        assert set(loss["counts"]) == set(CLASSES)
        assert sum(loss["counts"].values()) == loss["n_targets"] == n == len(loss["targets"]["rows"])
        assert sum(sum(c.values()) for c in loss["per_object"].values()) == n
        assert loss["counts"]["correct"] == loss["correct_evaluator"]  # per instance = the evaluator's count
        assert r.metrics["mask_ceiling"] == loss["mask_ceiling"] >= loss["shares"]["correct"]
        assert r.metrics["loss_n_wrong_pose"] == sum(loss["counts"][k] for k in ("nms", "selection", "refinement",
                                                                                "coarse"))
        src = loss["pose_sources"]
        assert sum(v["correct"] for v in src.values()) == loss["counts"]["correct"]
        assert all(r.metrics[f"correct_share_{s}"] == v["correct_share"] for s, v in src.items())
    gain = ensemble_gain(by["tight"], by["tight+bloated"], "bloated")
    assert gain["net"] == by["tight+bloated"]["counts"]["correct"] - by["tight"]["counts"]["correct"]
    assert gain["lost_to_added"] <= gain["lost"]
    assert {r[5] for r in by["tight"]["targets"]["rows"]} <= {"tight", ""}


def _rows(path):
    return json.loads(path.read_text())


def test_provenance_sidecar_names_a_segmenter_of_the_ensemble_per_row(real_ref):
    from bopbench.datasets.results import read_results_csv
    from bopbench.pipelines.provenance import provenance_path

    for r in real_ref.run.results:
        rows, est = _rows(provenance_path(r.csv_path)), read_results_csv(r.csv_path)
        assert [(e["scene_id"], e["im_id"], e["obj_id"]) for e in rows] == [(e.scene_id, e.im_id, e.obj_id) for e in est]
        assert {e["segmenter"] for e in rows} <= set(r.ensemble) and all(e["det_index"] >= 0 for e in rows)
        shares = [r.metrics[f"pose_share_{s}"] for s in r.ensemble]
        assert sum(shares) == pytest.approx(1.0)
    alone = next(r for r in real_ref.run.results if r.label == "tight")
    assert {e["segmenter"] for e in _rows(provenance_path(alone.csv_path))} == {"tight"}


def test_provenance_stable_across_schedulers_and_cache_reruns(real_ref, tmp_path):
    import dataclasses

    from pipelines_helpers import copy_cache

    from bopbench.pipelines.provenance import provenance_path
    from bopbench.pipelines.run import run_benchmark

    union = next(r for r in real_ref.run.results if r.label == "tight+bloated")
    want = provenance_path(union.csv_path).read_bytes()
    offline = ("ingestion", "query_caching", "candidates")  # the online nodes recomputed on the cluster
    for name, kw, stages in (("rerun", {}, None), ("cluster", {"workers": 2}, offline)):
        opts = dataclasses.replace(real_ref.opts, out_dir=tmp_path / name / "out", evaluate=False, track=False,
                                   ensembles=[("tight", "bloated")],
                                   cache_dir=copy_cache(real_ref.opts.cache_dir, tmp_path / name / "cache", stages), **kw)
        run = run_benchmark(opts)
        assert provenance_path(run.results[0].csv_path).read_bytes() == want, name


def test_report_shows_sources_gains_and_class_overlays(real_ref, synth_root, tmp_path):
    import re

    from bopbench.evaluation.loss_classes import ensemble_gain
    from bopbench.reports.build import build_report

    page = build_report(real_ref.uri, "t", out_dir=tmp_path / "report", dataset_root=synth_root,
                        n_overlays=1).read_text()
    data = json.loads(re.search(r'id="bopbench-data">(.*?)</script>', page).group(1))["segmentation_details"]
    by = {r.label: r for r in real_ref.run.results}
    union = by["tight+bloated"]
    assert [row[1:] for row in data["pose_sources"]] == [
        [s, union.metrics[f"pose_share_{s}"], union.metrics[f"correct_share_{s}"]] for s in ("tight", "bloated")]
    loss = {k: json.loads((r.out_dir / "evaluation.json").read_text())["loss_classes"] for k, r in by.items()}
    want = ensemble_gain(loss["tight"], loss["tight+bloated"], "bloated")
    assert [{k: g[k] for k in want} for g in data["gains"]] == [want]
    present = {c for v in loss.values() for c in v["counts"] if v["counts"][c]}
    assert {o["class"] for o in data["overlays"]} == present  # each class that occurs is drawn
    assert all((tmp_path / "report" / "overlays" / o["png"]).stat().st_size > 1000 for o in data["overlays"])


def test_loss_classes_equal_on_a_rerun_from_cache(real_ref, tmp_path):
    """The classes come from the cached stage records: a rerun (2 threads, nothing recomputed) gives the same."""
    import dataclasses

    from pipelines_helpers import copy_cache, ran

    from bopbench.pipelines.run import run_benchmark

    opts = dataclasses.replace(real_ref.opts, out_dir=tmp_path / "out", track=False, threads=2, bootstrap=0,
                               cache_dir=copy_cache(real_ref.opts.cache_dir, tmp_path / "cache"))
    run = run_benchmark(opts)
    assert not {s: k for s, k in ran(run).items() if s in ("matching", "refinement", "nms")}
    for again, ref in zip(run.results, real_ref.run.results):
        a, b = (json.loads((r.out_dir / "evaluation.json").read_text())["loss_classes"] for r in (again, ref))
        assert a == b and a["n_targets"] > 0
