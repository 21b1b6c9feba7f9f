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

    for r in real_ref.run.results:
        loss = json.loads((r.out_dir / "evaluation.json").read_text())["loss_classes"]
        n = int(load_matches(r.out_dir / "matches.npz").n_targets.sum())
        assert sum(loss["counts"].values()) == loss["n_targets"] == n
        assert sum(sum(c.values()) for c in loss["per_object"].values()) == n
        assert r.metrics["mask_ceiling"] == loss["mask_ceiling"] >= loss["shares"]["correct"]
