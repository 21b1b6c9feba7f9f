"""`bopbench compare RUN_A RUN_B`: runs named by evaluation folder, CSV or MLflow run; the paired table."""
from __future__ import annotations

import json

import pytest

from bopbench.datasets.results import results_filename, write_results_csv
from bopbench.evaluation import evaluate
from bopbench.evaluation.image_matches import save_matches
from bopbench.evaluation.perturb import perturbed_estimates
from bopbench.pipelines.cli import main

METRICS = ("mssd", "mspd")  # no VSD: no depth rendering, fast


def _eval_folder(tmp, ds, est, name):
    d = tmp / name
    d.mkdir()
    csv = write_results_csv(d / results_filename(name, ds.name), est)
    res, m = evaluate(ds, est, metrics=METRICS, progress=False, return_matches=True)
    save_matches(d / "matches.npz", m)
    (d / "evaluation.json").write_text(json.dumps({"AR": res["AR"]}))
    return d, csv, res


@pytest.fixture(scope="module")
def folders(tiny_ds, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("compare")
    full = perturbed_estimates(tiny_ds, seed=4, p_missing=0.0)
    first = (full[0].scene_id, full[0].im_id)
    less = [e for e in full if (e.scene_id, e.im_id) != first]
    return {"full": _eval_folder(tmp, tiny_ds, full, "full"), "less": _eval_folder(tmp, tiny_ds, less, "less")}


def _json_out(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


class TestCompareCli:
    def test_folders_and_table(self, folders, capsys):
        (a, _, ra), (b, _, rb) = folders["less"], folders["full"]
        assert main(["compare", str(a), str(b), "--bootstrap", "300"]) == 0
        out = capsys.readouterr().out
        assert "A: less" in out and "B: full" in out and "paired bootstrap over" in out and "AR_MSSD" in out
        got = _json_out(capsys, ["compare", str(a), str(b), "--bootstrap", "300", "--json"])
        main_d = got["differences"][0]
        assert main_d["score"] == "AR" and main_d["diff"] == pytest.approx(ra["AR"] - rb["AR"], abs=1e-15)
        assert main_d["diff"] < 0 and main_d["ci_low"] <= main_d["diff"] <= main_d["ci_high"] <= 0

    def test_itself_is_exactly_zero(self, folders, capsys):
        a = folders["full"][0]
        got = _json_out(capsys, ["compare", str(a), str(a / "evaluation.json"), "--json"])
        for d in got["differences"]:
            assert d["diff"] == d["ci_low"] == d["ci_high"] == 0.0 and d["flip_fraction"] == 0.0

    def test_runs_with_other_metric_sets_compare_on_the_common_ones(self, folders, tiny_ds, tmp_path, capsys):
        from bopbench.evaluation.bootstrap import identity_weights, scores_of_weights
        from bopbench.evaluation.image_matches import load_matches, restrict_metrics

        (a, _, ra), (_, _, _) = folders["less"], folders["full"]
        full = perturbed_estimates(tiny_ds, seed=4, p_missing=0.0)
        only_mssd, m = evaluate(tiny_ds, full, metrics=("mssd",), progress=False, return_matches=True)
        b = tmp_path / "full-mssd"
        b.mkdir()
        save_matches(b / "matches.npz", m)
        # the restriction scores as the evaluator does with only those metrics
        cut = restrict_metrics(load_matches(a / "matches.npz"), ("mssd",))
        less_mssd = evaluate(tiny_ds, [e for e in full if (e.scene_id, e.im_id) != (full[0].scene_id, full[0].im_id)],
                             metrics=("mssd",), progress=False)
        assert float(scores_of_weights(cut, identity_weights(cut.n_images))["AR"][0]) == less_mssd["AR"] == ra["AR_MSSD"]
        assert main(["compare", str(a), str(b), "--bootstrap", "200"]) == 0
        out = capsys.readouterr().out
        assert "A was scored with mssd,mspd, B with mssd: compared on mssd (AR over those)" in out
        got = _json_out(capsys, ["compare", str(a), str(b), "--bootstrap", "200", "--json"])
        assert got["metrics"] == ["mssd"] and [d["score"] for d in got["differences"]] == ["AR", "AR_MSSD"]
        assert got["differences"][0]["diff"] == pytest.approx(ra["AR_MSSD"] - only_mssd["AR"], abs=1e-15)
        with pytest.raises(Exception, match="cannot restrict them to vsd"):
            restrict_metrics(cut, ("vsd",))

    def test_a_csv_is_evaluated(self, folders, tiny_root, capsys):
        (a, _, _), (_, csv_b, _) = folders["less"], folders["full"]
        from_csv = _json_out(capsys, ["compare", str(a), str(csv_b), "--bop-root", str(tiny_root), "--metrics",
                                      "mssd,mspd", "--json", "--bootstrap", "200"])
        from_npz = _json_out(capsys, ["compare", str(a), str(folders["full"][0]), "--json", "--bootstrap", "200"])
        assert from_csv["differences"] == from_npz["differences"]

    def test_mlflow_run_by_name_and_prefix(self, folders, tmp_path, capsys):
        from mlflow.tracking import MlflowClient

        uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
        client = MlflowClient(tracking_uri=uri)
        exp = client.create_experiment("bopbench", artifact_location=(tmp_path / "art").as_uri())
        ids = {}
        for name in ("less", "full"):
            run = client.create_run(exp, run_name=f"synth-{name}", tags={"bopbench.role": "child"})
            client.log_artifact(run.info.run_id, str(folders[name][0] / "matches.npz"), artifact_path="eval")
            client.set_terminated(run.info.run_id)
            ids[name] = run.info.run_id
        by_path = _json_out(capsys, ["compare", str(folders["less"][0]), str(folders["full"][0]), "--json"])
        by_run = _json_out(capsys, ["compare", "synth-less", ids["full"][:10], "--tracking-uri", uri, "--json"])
        assert by_run["differences"] == by_path["differences"]
        assert by_run["a"]["label"] == "synth-less"

    def test_unknown_run_is_a_clear_error(self, folders, tmp_path, capsys):
        rc = main(["compare", "nope", str(folders["full"][0]), "--tracking-uri", f"sqlite:///{tmp_path / 'x.db'}"])
        err = capsys.readouterr().err
        assert rc == 2 and "'nope'" in err and "does not exist" in err

    def test_folder_without_results(self, tmp_path, folders, capsys):
        (tmp_path / "empty").mkdir()
        assert main(["compare", str(tmp_path / "empty"), str(folders["full"][0])]) == 2
        assert "no matches.npz" in capsys.readouterr().err


class TestRunEvaluationStep:
    """What `bopbench run` adds to each evaluation: intervals, matches.npz, the time spread."""

    def test_intervals_and_matches_file(self, tiny_ds, tmp_path):
        from bopbench.core.run_record import EVALUATION_FILE, MATCHES_FILE
        from bopbench.evaluation.bootstrap import BootstrapSettings
        from bopbench.evaluation.image_matches import load_matches
        from bopbench.evaluation.scoring import score_estimates, score_metrics

        est = perturbed_estimates(tiny_ds, seed=1)
        res = evaluate(tiny_ds, est, metrics=METRICS, progress=False)
        ev = score_estimates(tiny_ds, est, metrics=METRICS, bootstrap=BootstrapSettings(200, 3, 0.9))
        out = ev.write(tmp_path)
        assert out == json.loads((tmp_path / EVALUATION_FILE).read_text()) and out["AR"] == res["AR"]
        assert out["AR_ci_low"] < res["AR"] < out["AR_ci_high"] and out["AR_MSSD_ci_low"] <= out["AR_MSSD_ci_high"]
        assert out["ci"]["n_boot"] == 200 and out["ci"]["seed"] == 3 and out["ci"]["level"] == 0.9
        assert out["ci"]["seconds"] > 0
        assert set(out["ci"]["per_object"]) == {str(o) for o in res["per_object"]}
        assert load_matches(tmp_path / MATCHES_FILE).n_images == ev.matches.n_images
        logged = score_metrics(out)  # what the child run logs to MLflow
        assert logged == ev.metrics()
        assert (logged["AR_ci_low"], logged["AR_ci_high"]) == (out["AR_ci_low"], out["AR_ci_high"])
        for o, (lo, hi) in out["ci"]["per_object"].items():
            assert (logged[f"recall_obj_{o}_ci_low"], logged[f"recall_obj_{o}_ci_high"]) == (lo, hi)
        assert "AR_ci_low" not in score_estimates(tiny_ds, est, metrics=METRICS).scores

    def test_time_spread(self):
        from bopbench.pipelines.run import time_spread

        sp = time_spread([0.5, 1.0, 1.5, 2.0, 10.0])
        assert sp == {"mean": 3.0, "p50": 1.5, "p90": pytest.approx(6.8), "max": 10.0}
        assert time_spread([]) == {"mean": 0.0, "p50": 0.0, "p90": 0.0, "max": 0.0}


def test_eval_prints_the_intervals(folders, tiny_root, capsys):
    _, csv, res = folders["full"]
    args = ["eval", "--dataset-root", str(tiny_root), "--results", str(csv), "--metrics", "mssd,mspd"]
    got = _json_out(capsys, args + ["--json", "--bootstrap", "200"])
    assert got["AR"] == res["AR"] and got["AR_ci_low"] < got["AR"] < got["AR_ci_high"]
    assert got["ci"]["n_boot"] == 200 and set(got["ci"]["per_object"]) == {str(o) for o in res["per_object"]}
    assert main(args + ["--bootstrap", "200"]) == 0
    table = capsys.readouterr().out
    assert f"[{got['AR_ci_low']:.4f}, {got['AR_ci_high']:.4f}]" in table and "percentile bootstrap" in table
    assert "AR_ci_low" not in _json_out(capsys, args + ["--json", "--bootstrap", "0"])


def test_every_score_and_its_interval_is_tracked():
    """score_metrics logs each task's scores (SCORE_NAMES, BOP25's AP_MSSD_mm included) with their intervals."""
    from bopbench.evaluation import SCORE_NAMES
    from bopbench.pipelines.run import score_metrics

    ev = {}
    for i, k in enumerate(SCORE_NAMES["detection"]):
        ev.update({k: 0.5 + 0.01 * i, f"{k}_ci_low": 0.4 + 0.01 * i, f"{k}_ci_high": 0.6 + 0.01 * i})
    ev["AP_MSPD"] = None  # not evaluated: not logged
    logged = score_metrics(ev)
    mm = SCORE_NAMES["detection"].index("AP_MSSD_mm")
    assert (logged["AP_MSSD_mm"], logged["AP_MSSD_mm_ci_low"], logged["AP_MSSD_mm_ci_high"]) == (
        0.5 + 0.01 * mm, 0.4 + 0.01 * mm, 0.6 + 0.01 * mm)
    assert "AP_MSPD" not in logged and logged["AP_MSPD_ci_low"] == 0.4 + 0.01 * 2
    assert set(logged) == {f"{k}{b}" for k in SCORE_NAMES["detection"] for b in ("", "_ci_low", "_ci_high")} - {"AP_MSPD"}
