"""Known answers of the official BOP toolkit, checked in CI (where the toolkit cannot be installed).

``toolkit_answers/`` holds the files thodan/bop_toolkit's eval_bop19_pose.py / eval_bop24_pose.py
wrote (their ``scores_bop19.json`` / ``scores_bop24.json``, byte for byte, the toolkit's commit in
``answers.json``) for fixed inputs: tiny synthetic datasets by seed and layout (``synth``;
``--like itodd``, ``tless`` and ``hopev2``), re-made here (the generator writes the same bytes on
every CPU: their digests are checked), and the results CSVs the toolkit scored, stored beside the
answers. ``bopbench eval --eval-path`` must write the same scores files: the same bytes.

For the localization cases the toolkit's per-estimate error files (``eval_calc_errors.py``'s
``errors_<scene>.json``: VSD at every tau, MSSD, MSPD) are stored too, and bopbench's errors are
compared with them estimate by estimate: a wrong symmetry, visibility mask or estimate selection
shows up as a named estimate, not only as a moved average.
"""
from __future__ import annotations

import hashlib
import json
import math
import re

import numpy as np
import pytest
from toolkit_answers import (ANSWERS, ANSWERS_DIR, PRESET, RESULTS_DIR, dataset_digests, dataset_key, error_files,
                             make_dataset)

from bopbench.datasets.bop import BopDataset
from bopbench.datasets.results import read_results_table
from bopbench.evaluation.bop19 import bop19_jobs
from bopbench.evaluation.estimates import estimate_table
from bopbench.evaluation.runner import errors_of_jobs
from bopbench.evaluation.settings import EvalSettings
from bopbench.pipelines.cli import main

DOC = json.loads(ANSWERS.read_text())
CASES = DOC["cases"]
# Largest difference allowed between our scores and the toolkit's (they agree to the last digit
# today: the check below also compares the files' text).
TOL = 1e-12


DATASETS = sorted({(c["dataset_seed"], c.get("layout")) for c in CASES}, key=lambda k: (k[0], k[1] or ""))


@pytest.fixture(scope="module")
def roots(tiny_synth_root, tmp_path_factory, request):
    """BOP_ROOT per (seed, layout): seed 0 ``synth`` is the session's tiny dataset, seed 0 layouts
    the session's ``like_root`` where that fixture exists (the same bytes), the others made here."""
    assert PRESET == "tiny"
    try:
        like_root = request.getfixturevalue("like_root")
    except pytest.FixtureLookupError:
        like_root = None
    out = {}
    for seed, like in DATASETS:
        if seed == 0 and like is None:
            out[(seed, like)] = tiny_synth_root
        elif seed == 0 and like_root is not None and (like_root / like).is_dir():
            out[(seed, like)] = like_root
        else:
            root = tmp_path_factory.mktemp(f"ka_seed{seed}_{like or 'synth'}")
            make_dataset(root, seed, like)
            out[(seed, like)] = root
    return out


def test_recorded_with_this_generator():
    from bopbench.datasets.synth import GENERATOR_VERSION

    assert DOC["generator_version"] == GENERATOR_VERSION, (
        "the synthetic generator changed version since the toolkit's answers were recorded: re-record them "
        "where the toolkit is set up (python tests/evaluation/toolkit_answers.py)")
    assert len(DOC["toolkit"]["commit"]) == 40


@pytest.mark.parametrize("seed,like", DATASETS, ids=[dataset_key(*k) for k in DATASETS])
def test_fresh_dataset_is_the_recorded_one(roots, seed, like):
    got = dataset_digests(roots[(seed, like)] / (like or "synth"))
    want = DOC["dataset_sha256"][dataset_key(seed, like)]
    differ = sorted(k for k in set(got) | set(want) if got.get(k) != want.get(k))
    assert not differ, (f"dataset {dataset_key(seed, like)}: the freshly generated dataset differs from the one "
                        f"the toolkit scored in {', '.join(differ[:5])}: the generator (or the OpenGL driver) "
                        "changed; re-record")


@pytest.mark.parametrize("case", CASES, ids=[c["id"] for c in CASES])
def test_eval_path_scores_equal_the_toolkit(case, roots, tmp_path, capsys):
    like = case.get("layout")
    root = roots[(case["dataset_seed"], like)]
    stored = RESULTS_DIR / case["csv_name"]
    assert hashlib.sha256(stored.read_bytes()).hexdigest() == case["csv_sha256"], f"{stored}: changed since recorded"
    csv = tmp_path / "results" / case["csv_name"]
    csv.parent.mkdir()
    csv.write_bytes(stored.read_bytes())
    ev = tmp_path / "eval"
    assert main(["eval", "--dataset-root", str(root), "--results", str(csv), "--task", case["task"],
                 "--eval-path", str(ev), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    name = "scores_bop19.json" if case["task"] == "localization" else "scores_bop24.json"
    scores_file = ev / csv.name.split(".")[0] / name
    assert res["scores_file"] == str(scores_file)
    ref_file = ANSWERS_DIR / case["toolkit_file"]
    assert hashlib.sha256(ref_file.read_bytes()).hexdigest() == case["toolkit_file_sha256"]
    ours, ref = json.loads(scores_file.read_text()), json.loads(ref_file.read_text())
    assert sorted(ours) == sorted(ref)
    for k, v in ref.items():
        assert ours[k] == pytest.approx(v, abs=TOL), k
    assert scores_file.read_bytes() == ref_file.read_bytes()  # the toolkit's file, byte for byte
    assert 0.0 < min(v for k, v in ref.items() if "time" not in k) <= 1.0


LOC = [c for c in CASES if c["task"] == "localization"]
# Difference allowed per error value. MSSD and MSPD are computed in float64 by other code paths:
# relative 1e-12, or 1e-9 mm / px near 0 (measured: 1e-13 relative, 1.2e-13 px absolute). VSD is the fraction of the pixels of the two visible masks
# that disagree in depth; the toolkit's vispy renderer and ours may rasterise a few boundary pixels
# of the estimate differently (measured: 0 to 0.00075 on the recorded cases, R not a rotation being
# the largest), while the scores, thresholded every 0.05, are equal: absolute 0.002.
TOLERANCE = {"mssd": (1e-12, 1e-9), "mspd": (1e-12, 1e-9), "vsd": (0.0, 0.002)}


def _toolkit_errors(case_id: str) -> dict[tuple, float]:
    """``{(metric, tau index or 0, scene, im, obj, est_id, gt_id): error}`` of the stored files."""
    settings = EvalSettings()
    out = {}
    for f in error_files(case_id, "localization"):
        kind = f.parent.name.split("_")[0].removeprefix("error=")
        col = 0
        if kind == "vsd":
            tau = float(re.search(r"tau=([0-9.]+)", f.parent.name).group(1))
            col = int(np.argmin(np.abs(np.asarray(settings.vsd_taus) - tau)))
        for e in json.loads(f.read_text()):
            for gt_id, vals in e["errors"].items():
                out[(kind, col, e["scene_id"], e["im_id"], e["obj_id"], e["est_id"], int(gt_id))] = float(vals[0])
    return out


def _our_errors(root, case) -> dict[tuple, float]:
    ds = BopDataset.open(root, case.get("layout") or "synth")
    tab = estimate_table(read_results_table(RESULTS_DIR / case["csv_name"]))
    jobs, _, _ = bop19_jobs(tab, ds.targets_bop19())
    out = {}
    for res in errors_of_jobs(ds, jobs, ("vsd", "mssd", "mspd"), EvalSettings(), 1, False, "errors"):
        j = res.job
        for metric, err in res.errors.items():
            for e in range(err.shape[0]):
                for g in np.nonzero(j.est_obj[e] == res.gt_obj)[0]:
                    for col in range(err.shape[2]):
                        out[(metric, col, j.scene_id, j.im_id, int(j.est_obj[e]), int(j.est_id[e]), int(g))] = \
                            float(err[e, g, col])
    return out


@pytest.mark.parametrize("case", LOC, ids=[c["id"] for c in LOC])
def test_errors_equal_the_toolkit_estimate_by_estimate(case, roots):
    want = _toolkit_errors(case["id"].split("/")[0])
    assert want, f"{case['id']}: no stored error files"
    got = _our_errors(roots[(case["dataset_seed"], case.get("layout"))], case)
    missing = sorted(set(want) - set(got))[:5]
    assert not missing, f"estimates the toolkit scored and bopbench did not: {missing}"
    def close(k):
        rel, ab = TOLERANCE[k[0]]
        return want[k] == got[k] or (math.isfinite(want[k]) and abs(got[k] - want[k]) <= max(ab, rel * abs(want[k])))

    bad = [(k, want[k], got[k]) for k in want if not close(k)]
    assert not bad, f"{len(bad)} of {len(want)} errors differ, e.g. {bad[:5]}"
