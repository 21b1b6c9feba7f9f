"""BOP19 localization on the tiny synthetic dataset: GT gives AR = 1, known perturbations give
the recalls their thresholds imply, the target / inst_count rules hold."""
from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import pytest

from bopbench.core.errors import ConfigError, DataError
from bopbench.datasets.results import read_results_table, write_results_csv
from bopbench.evaluation.bop19 import evaluate_bop19
from bopbench.evaluation.perturb import gt_estimates

THS = np.arange(0.05, 0.51, 0.05)


def moved(est, shift):
    return replace(est, t=np.asarray(est.t, dtype=np.float64) + shift)


@pytest.fixture(scope="module")
def gt_est(tiny_ds):
    return gt_estimates(tiny_ds, time_s=0.5)


@pytest.fixture(scope="module")
def gt_scores(tiny_ds, gt_est, tmp_path_factory):
    """Scores of the GT poses, read back from a written CSV (the whole path a user takes)."""
    csv = write_results_csv(tmp_path_factory.mktemp("gtcsv") / "gt_synth-test.csv", gt_est)
    return evaluate_bop19(tiny_ds, read_results_table(csv, obj_ids=tiny_ds.obj_ids), progress=False)


class TestGroundTruth:
    def test_gt_poses_score_one(self, gt_scores, tiny_ds):
        for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
            assert gt_scores[k] == 1.0, k
        for m in ("vsd", "mssd", "mspd"):
            assert gt_scores["recalls"][m] == [1.0] * (100 if m == "vsd" else 10)
        assert set(gt_scores["per_object"]) == set(tiny_ds.obj_ids)
        assert all(v == 1.0 for v in gt_scores["per_object"].values())
        assert all(v == 1.0 for v in gt_scores["per_scene"].values())
        assert gt_scores["mean_time"] == 0.5
        n_inst = sum(t.inst_count for t in tiny_ds.targets_bop19())
        assert gt_scores["n_targets"] == n_inst
        assert gt_scores["n_ignored"] == 0 and gt_scores["n_evaluated"] == gt_scores["n_estimates"]

    def test_workers_give_the_same_scores(self, tiny_ds, gt_est):
        half = [moved(e, [0.0, 0.0, 12.0 * (k % 3)]) for k, e in enumerate(gt_est)]
        one = evaluate_bop19(tiny_ds, half, workers=1, progress=False)
        two = evaluate_bop19(tiny_ds, half, workers=2, progress=False)
        for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "recalls", "per_object", "per_scene"):
            assert one[k] == two[k], k


class TestKnownPerturbations:
    def test_translation_gives_the_recalls_of_its_thresholds(self, tiny_ds, gt_est):
        # every estimate shifted by 0.22 x its object's diameter: MSSD / d = 0.22, correct for
        # thresholds 0.25 .. 0.5 only
        rng = np.random.default_rng(0)
        est = []
        for e in gt_est:
            u = rng.normal(size=3)
            est.append(moved(e, 0.22 * tiny_ds.objects[e.obj_id].diameter * u / np.linalg.norm(u)))
        res = evaluate_bop19(tiny_ds, est, metrics="mssd", progress=False)
        want = [float(th > 0.22) for th in THS]
        assert res["recalls"]["mssd"] == want
        assert res["AR_MSSD"] == pytest.approx(0.6, abs=1e-12)
        assert res["AR"] == res["AR_MSSD"] and res["AR_VSD"] is None and "AR_MSSD only" in res["note"]

    def test_far_off_estimates_lower_every_metric_by_their_share(self, tiny_ds, gt_est):
        far = {k for k in range(len(gt_est)) if k % 3 == 1}
        est = [moved(e, [1000.0, 0.0, 0.0]) if k in far else e for k, e in enumerate(gt_est)]
        res = evaluate_bop19(tiny_ds, est, progress=False)
        share = 1.0 - len(far) / len(gt_est)
        for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
            assert res[k] == pytest.approx(share, abs=1e-12), k
        for o, v in res["per_object"].items():
            ks = [k for k, e in enumerate(gt_est) if e.obj_id == o]
            assert v == pytest.approx(1.0 - len(far & set(ks)) / len(ks), abs=1e-12)

    def test_missing_estimates_count_as_misses(self, tiny_ds, gt_est):
        est = gt_est[::2]
        res = evaluate_bop19(tiny_ds, est, metrics=("mssd", "mspd"), progress=False)
        assert res["AR"] == pytest.approx(len(est) / len(gt_est), abs=1e-12)

    def test_only_the_inst_count_best_scored_estimates_count(self, tiny_ds, gt_est):
        # a far-off estimate scored above a single-instance target's correct one takes its only slot
        single = [t for t in tiny_ds.targets_bop19() if t.inst_count == 1]
        t0 = single[0]
        correct = next(e for e in gt_est if (e.scene_id, e.im_id, e.obj_id) == (t0.scene_id, t0.im_id, t0.obj_id))
        est = list(gt_est) + [replace(moved(correct, [500.0, 0, 0]), score=2.0)]
        res = evaluate_bop19(tiny_ds, est, metrics="mssd", progress=False)
        assert res["AR"] == pytest.approx(1.0 - 1.0 / len(gt_est), abs=1e-12)
        assert res["n_beyond_inst_count"] == 1
        # the same estimate scored below the correct one changes nothing
        est[-1] = replace(est[-1], score=0.5)
        assert evaluate_bop19(tiny_ds, est, metrics="mssd", progress=False)["AR"] == 1.0

    def test_estimates_of_non_target_images_are_ignored_and_counted(self, tiny_ds, gt_est):
        e = gt_est[0]
        extra = [replace(e, im_id=9999), replace(e, im_id=9998, score=0.3)]
        res = evaluate_bop19(tiny_ds, list(gt_est) + extra, metrics="mssd", progress=False)
        assert res["AR"] == 1.0 and res["n_ignored"] == 2 and res["n_estimates"] == len(gt_est) + 2

    def test_image_subset(self, tiny_ds, gt_est):
        sid = tiny_ds.scene_ids[0]
        iid = tiny_ds.image_ids(sid)[0]
        res = evaluate_bop19(tiny_ds, gt_est, metrics="mssd", progress=False, images=[(sid, iid)])
        assert res["AR"] == 1.0
        assert res["n_targets"] == sum(t.inst_count for t in tiny_ds.targets_bop19()
                                       if (t.scene_id, t.im_id) == (sid, iid))
        assert res["n_ignored"] == sum(1 for e in gt_est if (e.scene_id, e.im_id) != (sid, iid))


class TestInputs:
    def test_unknown_metric(self, tiny_ds, gt_est):
        with pytest.raises(ConfigError, match="unknown or empty; choose from vsd, mssd, mspd"):
            evaluate_bop19(tiny_ds, gt_est, metrics="add", progress=False)

    def test_unknown_object_names_the_line(self, tiny_ds, gt_est):
        est = list(gt_est)
        est[3] = replace(est[3], obj_id=77)
        with pytest.raises(DataError, match=r"line 5 \[obj_id\]: obj_id 77 is not an object"):
            evaluate_bop19(tiny_ds, est, progress=False)

    def test_mssd_mspd_need_no_depth_but_vsd_does(self, tiny_root, tiny_ds, gt_est, tmp_path):
        from bopbench.datasets.bop import BopDataset

        shutil.copytree(tiny_root / "synth", tmp_path / "synth", ignore=shutil.ignore_patterns("depth", "rgb"))
        ds = BopDataset.open(tmp_path, "synth")
        res = evaluate_bop19(ds, gt_est, metrics=("mssd", "mspd"), progress=False)
        assert res["AR"] == 1.0 and res["AR_VSD"] is None
        with pytest.raises(DataError, match="depth"):
            evaluate_bop19(ds, gt_est, metrics=("vsd",), progress=False)
