"""Known answers of the official BOP toolkit: the inputs and the recorder.

The toolkit cannot be installed in CI (it is not on the package registry), so its outputs for
fixed inputs are recorded once where it is set up (see docs/evaluation.md) into the folder
``toolkit_answers/`` beside this file: ``answers.json`` (the toolkit's commit, the cases, the
digests of the datasets), ``results/`` (the results CSVs the toolkit scored, stored as they were)
and ``toolkit/<case>/<task>/`` (the scores files the toolkit wrote, byte for byte). The known-answer
tests (``test_toolkit_known_answers.py``) re-make the datasets in CI, check their digests, and check
that ``bopbench eval --eval-path`` writes the same files, byte for byte.

An input is a tiny synthetic dataset (by seed, preset and layout: the embedded ``synth`` one, or
``synth --like itodd`` / ``tless`` / ``hopev2`` with its GT, so ITODD's 1280 x 960 images and VSD
delta of 5 mm, T-LESS's 720 x 540 ``test_primesense`` and HOPEv2's 1920 x 1080 MSPD scaling are
exercised; the generator's output is the same bytes on every CPU, and its files' digests are
recorded) and a results CSV made from its GT by :mod:`bopbench.evaluation.perturb` when the case
was recorded (stored: the CSV's bytes never depend on the machine the tests run on). Re-record
(after a toolkit update or a generator version change) with::

    BOP_TOOLKIT_DIR=... BOP_TOOLKIT_PYTHON=... .venv/bin/python tests/evaluation/toolkit_answers.py [WORK] [--all]

(without ``--all`` only the cases missing from the record are run). The toolkit's
``dataset_params.py`` must know the dataset ``synth`` and, for the ``--like`` layouts, give a
bopbench synthetic dataset (``dataset_info.md`` starting ``# bopbench synthetic dataset``) its own
obj_ids (models_eval) and scene ids (split folder); "synth": 15 goes into the ``vsd_deltas`` of
``scripts/eval_bop19_pose.py`` and ``eval_calc_errors.py``.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ANSWERS_DIR = Path(__file__).with_name("toolkit_answers")
ANSWERS = ANSWERS_DIR / "answers.json"
RESULTS_DIR = ANSWERS_DIR / "results"
TOOLKIT_DIR = ANSWERS_DIR / "toolkit"

# (case id, dataset seed, layout (None: synth), estimates recipe, tasks). Recipes: "gt" (GT poses, score 1, time 0.5),
# "gt_round3" (GT with R rounded to 3 decimals: not exactly orthonormal), "perturbed" (kwargs of
# perturbed_estimates), each optionally with "unknown_time_images": n (time -1 on the rows of the
# first n images, so the toolkit's average time is -1).
CASES = [
    ("s0-pert3", 0, None, {"kind": "perturbed", "seed": 3, "p_wrong_obj": 0.15, "score_levels": 20,
                           "n_off_target": 2, "p_extra": 0.3}, ("localization", "detection")),
    ("s0-pert7", 0, None, {"kind": "perturbed", "seed": 7, "p_missing": 0.3, "p_swap": 0.3}, ("localization",)),
    ("s0-gt-round3", 0, None, {"kind": "gt_round3"}, ("localization",)),
    ("s1-pert5-notime", 1, None, {"kind": "perturbed", "seed": 5, "p_wrong_obj": 0.2, "unknown_time_images": 1},
     ("localization", "detection")),
    ("itodd-s0-pert3", 0, "itodd", {"kind": "perturbed", "seed": 3, "p_wrong_obj": 0.15, "p_extra": 0.3},
     ("localization", "detection")),
    ("tless-s0-pert4", 0, "tless", {"kind": "perturbed", "seed": 4, "p_swap": 0.3}, ("localization",)),
    # 1920 x 1080: MSPD scaled by 640 / 1920; the toolkit evaluates HOPEv2 by BOP24 detection only
    ("hopev2-s0-pert6", 0, "hopev2", {"kind": "perturbed", "seed": 6, "p_wrong_obj": 0.1, "score_levels": 5,
                                      "p_extra": 0.4}, ("detection",)),
]
PRESET = "tiny"


def dataset_files(ds_path: Path) -> list[Path]:
    """The files of a synthetic dataset that the pose evaluation reads (what its digest covers): the
    evaluation models, the root's JSON files (camera, targets), per scene its GT, GT info and
    camera files and depth images."""
    files = [p for p in ds_path.glob("models_eval/*") if p.is_file()]
    files += [p for p in ds_path.glob("*.json") if p.is_file()]
    for split in sorted(p for p in ds_path.iterdir() if p.is_dir() and p.name.startswith("test")):
        for scene in sorted(p for p in split.iterdir() if p.is_dir()):
            files += [scene / f"{n}.json" for n in ("scene_camera", "scene_gt", "scene_gt_info")]
            files += sorted((scene / "depth").iterdir())
    return sorted(files)


def dataset_digests(ds_path: Path) -> dict[str, str]:
    """``{relative path: sha256}`` of :func:`dataset_files`."""
    return {str(p.relative_to(ds_path)): hashlib.sha256(p.read_bytes()).hexdigest() for p in dataset_files(ds_path)}


def make_estimates(ds, recipe: dict):
    """The estimates of a recipe (see :data:`CASES`); deterministic."""
    from bopbench.evaluation.perturb import gt_estimates, perturbed_estimates

    kind = recipe["kind"]
    opts = {k: v for k, v in recipe.items() if k not in ("kind", "unknown_time_images")}
    if kind == "gt":
        est = gt_estimates(ds)
    elif kind == "gt_round3":
        est = [replace(e, R=np.round(e.R, 3)) for e in gt_estimates(ds)]
    elif kind == "perturbed":
        est = perturbed_estimates(ds, **opts)
    else:
        raise ValueError(f"unknown recipe kind {kind!r}")
    n = int(recipe.get("unknown_time_images", 0))
    if n:
        first = sorted({(e.scene_id, e.im_id) for e in est})[:n]
        est = [replace(e, time=-1.0) if (e.scene_id, e.im_id) in first else e for e in est]
    return est


def scores_name(task: str) -> str:
    """The toolkit's scores file of a task."""
    return "scores_bop19.json" if task == "localization" else "scores_bop24.json"


def toolkit_file(case_id: str, task: str) -> Path:
    """Where the toolkit's scores file of a case and task is stored."""
    return TOOLKIT_DIR / case_id / task / scores_name(task)


def error_files(case_id: str, task: str) -> list[Path]:
    """The toolkit's per-estimate error files stored for a case and task
    (``errors/error=<type>.../errors_<scene>.json``)."""
    return sorted((TOOLKIT_DIR / case_id / task / "errors").glob("error=*/errors_*.json"))


def store_error_files(case_id: str, task: str, result_eval_dir: Path) -> int:
    """Copy the toolkit's ``error=*/errors_*.json`` of one scored CSV (``result_eval_dir`` = its
    eval folder) next to its scores file; how many."""
    n = 0
    for f in sorted(Path(result_eval_dir).glob("error=*/errors_*.json")):
        dst = TOOLKIT_DIR / case_id / task / "errors" / f.parent.name / f.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(f.read_bytes())
        n += 1
    return n


def csv_name(case_id: str, dataset: str) -> str:
    """``<method>_<dataset>-test.csv`` with the case id as the method (no '_')."""
    return f"{case_id}_{dataset}-test.csv"


def dataset_key(seed: int, like: str | None) -> str:
    """The key of a dataset's digests in the JSON: ``"0"`` (synth), ``"0/itodd"``."""
    return str(seed) if like is None else f"{seed}/{like}"


def make_dataset(root: Path, seed: int, like: str | None) -> Path:
    """Generate the tiny dataset of ``(seed, like)`` (with GT) under ``root`` unless it is there."""
    from bopbench.datasets.synth import generate

    path = root / (like or "synth")
    if not (path / "dataset_info.md").is_file():
        generate(root, seed=seed, preset=PRESET, like=like, with_gt=True)
    return path


def make_inputs(root: Path, seed: int, like: str | None, recipe: dict, case_id: str,
                out_dir: Path) -> tuple[Path, dict[str, str]]:
    """Generate (or reuse) the dataset and write the case's CSV into ``out_dir``; ``(csv, dataset digests)``."""
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import write_results_csv

    path = make_dataset(root, seed, like)
    ds = BopDataset.open(root, path.name)
    csv = write_results_csv(out_dir / csv_name(case_id, path.name), make_estimates(ds, recipe))
    return csv, dataset_digests(path)


def record(work: Path, redo_all: bool = False) -> dict:
    """Run the toolkit on the cases (all, or those missing from :data:`ANSWERS`), store the CSVs
    and the toolkit's scores files; returns the document of ``answers.json``."""
    from bopbench.datasets.synth import GENERATOR_VERSION
    from bopbench.evaluation.toolkit_ref import find_toolkit, run_toolkit

    tk, why = find_toolkit()
    if tk is None:
        raise SystemExit(why)
    commit_file = tk.root / "COMMIT_ID"
    commit = commit_file.read_text().strip() if commit_file.is_file() else os.environ.get("BOP_TOOLKIT_COMMIT", "")
    if not commit:
        raise SystemExit(f"{commit_file}: missing; write the toolkit's commit id there (or set BOP_TOOLKIT_COMMIT)")
    doc = {"toolkit": {"repository": "https://github.com/thodan/bop_toolkit", "commit": commit,
                       "scripts": ["scripts/eval_bop19_pose.py", "scripts/eval_bop24_pose.py"],
                       "local_changes": "bop_toolkit_lib/dataset_params.py taught the dataset 'synth' (obj_ids "
                                        "from models_eval/models_info.json, scene ids from test/, im_size from "
                                        "camera.json) and, for bopbench's --like datasets, their obj_ids and scene "
                                        "ids; \"synth\": 15 in the vsd_deltas of eval_bop19_pose.py and "
                                        "eval_calc_errors.py; renderer vispy (EGL, surfaceless)"},
           "generator_version": GENERATOR_VERSION, "preset": PRESET, "dataset_sha256": {}, "cases": []}
    old = json.loads(ANSWERS.read_text()) if ANSWERS.is_file() and not redo_all else None
    if old is not None and (old["toolkit"]["commit"], old["generator_version"]) != (commit, GENERATOR_VERSION):
        old = None  # another toolkit or generator: record everything again
    done = {c["id"]: {"layout": None, **c} for c in old["cases"]} if old else {}
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    for case_id, seed, like, recipe, tasks in CASES:
        root = work / f"seed{seed}"
        csv, digests = make_inputs(root, seed, like, recipe, case_id, work / "results")
        key = dataset_key(seed, like)
        if old is not None and key in old["dataset_sha256"] and old["dataset_sha256"][key] != digests:
            raise SystemExit(f"dataset {key}: differs from the recorded one; re-record everything (--all)")
        doc["dataset_sha256"][key] = digests
        stored = RESULTS_DIR / csv.name
        for task in tasks:
            if f"{case_id}/{task}" in done:
                doc["cases"].append(done[f"{case_id}/{task}"])
                continue
            stored.write_bytes(csv.read_bytes())
            eval_dir = work / "eval" / case_id / task
            ref = run_toolkit(tk, root, csv, task=task, eval_dir=eval_dir)
            out = toolkit_file(case_id, task)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes((eval_dir / csv.stem / scores_name(task)).read_bytes())
            if task == "localization":
                store_error_files(case_id, task, eval_dir / csv.stem)
            scores = {k: v for k, v in ref.items() if k not in ("seconds", "command")}
            print(f"{case_id} {task}: {scores} ({ref['seconds']:.0f} s)", flush=True)
            doc["cases"].append({
                "id": f"{case_id}/{task}", "dataset_seed": seed, "layout": like, "estimates": recipe, "task": task,
                "csv_name": csv.name, "csv_sha256": hashlib.sha256(csv.read_bytes()).hexdigest(),
                "toolkit_file": str(out.relative_to(ANSWERS_DIR)),
                "toolkit_file_sha256": hashlib.sha256(out.read_bytes()).hexdigest()})
    return doc


if __name__ == "__main__":
    import tempfile

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    args = [a for a in sys.argv[1:] if a != "--all"]
    work = Path(args[0]) if args else Path(tempfile.mkdtemp(prefix="toolkit_answers_"))
    doc = record(work, redo_all="--all" in sys.argv[1:])
    ANSWERS.parent.mkdir(parents=True, exist_ok=True)
    ANSWERS.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"wrote {ANSWERS}")
