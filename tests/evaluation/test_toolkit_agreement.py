"""Side by side with the official BOP toolkit (its eval_bop19_pose.py / eval_bop24_pose.py run as
subprocesses) on the tiny synthetic dataset with randomly perturbed GT poses.

Runs when BOP_TOOLKIT_DIR / BOP_TOOLKIT_PYTHON point at a toolkit checkout taught the 'synth'
dataset (see docs/evaluation.md); skipped otherwise, with the reason.
"""
from __future__ import annotations

import pytest

from bopbench.datasets.results import read_results_table, write_results_csv
from bopbench.evaluation import evaluate
from bopbench.evaluation.perturb import perturbed_estimates
from bopbench.evaluation.toolkit_ref import find_toolkit, run_toolkit

pytestmark = pytest.mark.toolkit
TOL = 1e-6


@pytest.fixture(scope="module")
def toolkit():
    tk, why = find_toolkit()
    if tk is None:
        pytest.skip(f"official BOP toolkit comparison skipped: {why}")
    return tk


@pytest.fixture(scope="module")
def csv(tiny_ds, tmp_path_factory):
    est = perturbed_estimates(tiny_ds, seed=3, p_wrong_obj=0.15, score_levels=20, n_off_target=2, p_extra=0.3)
    return write_results_csv(tmp_path_factory.mktemp("tk") / "pert_synth-test.csv", est)


def test_bop19_equals_the_toolkit(toolkit, tiny_root, tiny_ds, csv):
    ours = evaluate(tiny_ds, read_results_table(csv), task="localization", progress=False)
    ref = run_toolkit(toolkit, tiny_root, csv, task="localization")
    assert 0.0 < ours["AR"] < 1.0  # a test that can tell scores apart
    assert ours["AR_VSD"] == pytest.approx(ref["bop19_average_recall_vsd"], abs=TOL)
    assert ours["AR_MSSD"] == pytest.approx(ref["bop19_average_recall_mssd"], abs=TOL)
    assert ours["AR_MSPD"] == pytest.approx(ref["bop19_average_recall_mspd"], abs=TOL)
    assert ours["AR"] == pytest.approx(ref["bop19_average_recall"], abs=TOL)
    assert ours["mean_time"] == pytest.approx(ref["bop19_average_time_per_image"], abs=TOL)


def test_bop24_equals_the_toolkit(toolkit, tiny_root, tiny_ds, csv):
    ours = evaluate(tiny_ds, read_results_table(csv), task="detection", progress=False)
    ref = run_toolkit(toolkit, tiny_root, csv, task="detection")
    assert 0.0 < ours["AP"] < 1.0
    assert ours["AP_MSSD"] == pytest.approx(ref["bop24_mAP_mssd"], abs=TOL)
    assert ours["AP_MSPD"] == pytest.approx(ref["bop24_mAP_mspd"], abs=TOL)
    assert ours["AP_MSSD_mm"] == pytest.approx(ref["bop24_mAP_mssd_mm"], abs=TOL)
    assert ours["AP"] == pytest.approx(ref["bop24_mAP"], abs=TOL)
    assert ours["mean_time"] == pytest.approx(ref["bop24_average_time_per_image"], abs=TOL)


@pytest.mark.parametrize("task", ["localization", "detection"])
def test_eval_path_scores_file_equals_the_toolkits(toolkit, tiny_root, csv, tmp_path, capsys, task):
    """`bopbench eval --eval-path` writes the toolkit's scores file: same path, keys, values and text."""
    import json

    from bopbench.pipelines.cli import main

    name = "scores_bop19.json" if task == "localization" else "scores_bop24.json"
    run_toolkit(toolkit, tiny_root, csv, task=task, eval_dir=tmp_path / "tk")
    ref_file = tmp_path / "tk" / csv.stem / name
    assert main(["eval", "--dataset-root", str(tiny_root), "--results", str(csv), "--task", task,
                 "--eval-path", str(tmp_path / "ours"), "--json"]) == 0
    capsys.readouterr()
    ours_file = tmp_path / "ours" / csv.stem / name
    ours, ref = json.loads(ours_file.read_text()), json.loads(ref_file.read_text())
    assert sorted(ours) == sorted(ref)
    for k in ref:
        assert ours[k] == pytest.approx(ref[k], abs=TOL), k
    assert ours_file.read_text() == ref_file.read_text()
