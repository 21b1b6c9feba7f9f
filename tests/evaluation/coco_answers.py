"""Known answers of the official BOP toolkit for BOP22 segmentation / 2D detection: the recorder.

For each case a synthetic dataset is generated, the toolkit's ``scripts/calc_gt_coco.py`` makes its
``scene_gt_coco.json`` and ``scene_gt_coco_modal.json`` from the masks, and its
``scripts/eval_bop22_coco.py`` scores each simulated segmenter's detections file (``segm``, ``bbox``
amodal, ``bbox`` modal). What is kept, under ``coco_answers/<case>/`` beside this file, is what CI needs
without regenerating anything (the generator's bytes may change):

- ``root/<dataset>/``: a BOP_ROOT holding the inputs the evaluation reads: the toolkit's GT COCO files,
  the targets file, ``camera.json`` and ``models_eval/models_info.json``;
- ``results/``: the detections files as scored;
- ``toolkit/<result name>/scores_bop22_coco_*.json``: the toolkit's output files, their text as written;
- ``coco_answers.json`` (beside this file): the toolkit's and the cocoapi fork's commits, the commands,
  and the sha256 of every stored file.

``test_coco_known_answers.py`` runs ``bopbench eval --task segmentation|detection2d --eval-path`` on the
stored inputs and compares the bytes. The recorder also checks that bopbench's own GT, built from the
dataset's masks (:mod:`bopbench.datasets.coco_gt`), equals the toolkit's. Re-record with::

    BOP_TOOLKIT_DIR=... BOP_TOOLKIT_PYTHON=... COCOAPI_COMMIT=... python tests/evaluation/coco_answers.py WORK

The toolkit's scripts are run unchanged through ``toolkit_synth_shim.py`` (it lets the toolkit's
``dataset_params`` read a bopbench synthetic dataset).
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).parent
STORE = HERE / "coco_answers"
ANSWERS = HERE / "coco_answers.json"
SHIM = HERE / "toolkit_synth_shim.py"
# (case, seed, preset, like, images): images "ignored" keeps the targets of the images holding a GT
# instance that the evaluation ignores (visible fraction < 0.1), and the detections of those images and of one
# other image of each of their scenes.
CASES = [("synth-tiny", 0, "tiny", None, None), ("tless-tiny", 0, "tiny", "tless", None),
         ("synth-default-ignored", 0, "default", None, "ignored")]
RUNS = [("segm", "amodal"), ("bbox", "amodal"), ("bbox", "modal")]
TASK_OF = {"segm": "segmentation", "bbox": "detection2d"}


def _toolkit(tk_dir: Path, python: Path, root: Path, script: str, *args: str) -> str:
    cmd = [str(python), str(SHIM), str(root), f"scripts/{script}", *args]
    env = dict(os.environ, BOP_PATH=str(root), PYOPENGL_PLATFORM="egl", EGL_PLATFORM="surfaceless")
    proc = subprocess.run(cmd, cwd=tk_dir, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{script} failed:\n{(proc.stdout + proc.stderr)[-3000:]}")
    return " ".join(["python", "toolkit_synth_shim.py", "BOP_ROOT", f"scripts/{script}", *args])


def _restrict(ds_path: Path, work_ds) -> set[tuple[int, int]]:
    """Keep the targets of images with an ignored GT instance; the images whose detections are kept
    (those, and one image of each of their scenes that is no target)."""
    from bopbench.datasets.writer import write_json

    targets = json.loads((ds_path / "test_targets_bop19.json").read_text())
    keep = {(s, im) for s in work_ds.scene_ids for im, infos in work_ds.scene_gt_info(s).items()
            if any(0 < i.px_count_visib and i.visib_fract < 0.1 for i in infos)}
    write_json(ds_path / "test_targets_bop19.json", [t for t in targets if (t["scene_id"], t["im_id"]) in keep])
    others = {(s, min(im for im in work_ds.image_ids(s) if (s, im) not in keep)) for s, _ in keep}
    return keep | others


def _make_case(work: Path, seed: int, preset: str, like: str | None, images: str | None):
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.synth import generate

    root = work / "root"
    if not root.is_dir():
        generate(root, seed=seed, preset=preset, like=like, with_gt=True)
    ds = BopDataset.open(root, like or "synth")
    kept = _restrict(ds.path, ds) if images == "ignored" else None
    return BopDataset.open(root, ds.name), kept


def _results(ds, kept: set[tuple[int, int]] | None, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for seg in ds.find_segmenters():
        entries = [e for e in json.loads(ds.default_detections(seg).read_text())
                   if kept is None or (e["scene_id"], e["image_id"]) in kept]
        files.append(out / ds.default_detections(seg).name)
        files[-1].write_text(json.dumps(entries))
    return files


def _check_own_gt(ds) -> None:
    from bopbench.datasets.coco_gt import build_scene_gt_coco, target_image_ids, mask_files

    for s in ds.scene_ids:
        for bt, name in (("amodal", "scene_gt_coco.json"), ("modal", "scene_gt_coco_modal.json")):
            path = ds.scene_path(s) / name
            if not path.is_file():
                continue
            tk = json.loads(path.read_text())
            ours = build_scene_gt_coco(ds, s, target_image_ids(ds, s), mask_files(ds), bt)
            if tk["annotations"] != ours["annotations"] or tk["categories"] != [
                    {k: c[k] for k in ("id", "name", "supercategory")} for c in ours["categories"]]:
                raise SystemExit(f"{path}: bopbench's GT built from the masks differs from the toolkit's")


def _store(case: str, ds, results: list[Path], eval_dir: Path) -> dict[str, str]:
    dst = STORE / case
    shutil.rmtree(dst, ignore_errors=True)
    keep = [ds.camera_json_path, ds.path / "test_targets_bop19.json", ds.path / "models_eval" / "models_info.json"]
    keep += sorted(ds.split_dir.glob("*/scene_gt_coco*.json"))
    for p in keep:
        (dst / "root" / ds.name / p.relative_to(ds.path)).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, dst / "root" / ds.name / p.relative_to(ds.path))
    for p in results:
        (dst / "results").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(p, dst / "results" / p.name)
    shutil.copytree(eval_dir, dst / "toolkit")
    return {str(p.relative_to(dst)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(dst.rglob("*")) if p.is_file()}


def record(work: Path) -> dict:
    """Run the toolkit on every case; write the store and :data:`ANSWERS`; return the document."""
    tk_dir, python = Path(os.environ["BOP_TOOLKIT_DIR"]), Path(os.environ["BOP_TOOLKIT_PYTHON"])
    commit = (tk_dir / "COMMIT_ID").read_text().strip() if (tk_dir / "COMMIT_ID").is_file() else \
        os.environ["BOP_TOOLKIT_COMMIT"]
    doc = {"toolkit": {"repository": "https://github.com/thodan/bop_toolkit", "commit": commit},
           "cocoapi": {"repository": "https://github.com/MartinSmeyer/cocoapi", "commit": os.environ["COCOAPI_COMMIT"]},
           "cases": {}}
    for case, seed, preset, like, images in CASES:
        ds, kept = _make_case(work / case, seed, preset, like, images)
        cmds = [_toolkit(tk_dir, python, ds.root, "calc_gt_coco.py", f"--dataset={ds.name}",
                         f"--dataset_split={ds.split.split('_')[0]}", f"--bbox_type={bt}")
                for bt in ("amodal", "modal")]
        _check_own_gt(ds)
        results = _results(ds, kept, work / case / "results")
        eval_dir = work / case / "eval"
        shutil.rmtree(eval_dir, ignore_errors=True)
        names = ",".join(p.name for p in results)
        for ann, bt in RUNS:
            cmds.append(_toolkit(tk_dir, python, ds.root, "eval_bop22_coco.py", f"--results_path={results[0].parent}",
                                 f"--eval_path={eval_dir}", f"--ann_type={ann}", f"--bbox_type={bt}",
                                 f"--result_filenames={names}"))
        doc["cases"][case] = {"seed": seed, "preset": preset, "like": like, "images": images, "dataset": ds.name,
                              "commands": cmds, "files": _store(case, ds, results, eval_dir)}
    ANSWERS.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    return doc


if __name__ == "__main__":
    record(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("/tmp/coco_answers_work"))
