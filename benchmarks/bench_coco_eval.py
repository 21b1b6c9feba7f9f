"""BOP22 segmentation / 2D detection: ``bopbench eval --task segmentation|detection2d`` vs the official
toolkit's ``eval_bop22_coco.py``, side by side on the same files: values and wall times.

    BOP_TOOLKIT_DIR=... BOP_TOOLKIT_PYTHON=... python benchmarks/bench_coco_eval.py --bop-root ROOT \\
        --dataset NAME [--segmenters a,b] [--work DIR]

- a working copy of ``ROOT/NAME`` is made under ``--work`` (symbolic links to the source's files; the
  source is never written);
- where the dataset has no ``mask_visib/``, the toolkit's ``calc_gt_masks.py`` computes them there,
  and its ``calc_gt_coco.py`` writes the COCO GT (both timed: the GT preparation);
- both tools score each segmenter's default-detections file (``segm`` and ``bbox``) against that GT;
  bopbench's ``eval`` is timed as the command a user runs (a child process, import included);
- bopbench also scores the source dataset itself, where it finds or computes the GT on its own.

The toolkit's scripts run unchanged through ``tests/evaluation/toolkit_synth_shim.py`` (a bopbench
synthetic dataset is read with its own scene and object ids). Prints measurements; asserts nothing.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHIM = REPO / "tests" / "evaluation" / "toolkit_synth_shim.py"
ENV = dict(os.environ, PYOPENGL_PLATFORM="egl", EGL_PLATFORM="surfaceless")


def _timed(cmd: list[str], cwd: Path | None = None) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=cwd, env=ENV, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed:\n{(proc.stdout + proc.stderr)[-3000:]}")
    return time.perf_counter() - t0


def _link_copy(src: Path, dst: Path) -> None:
    """``dst`` mirrors ``src`` by links to its files; folders are real (so the toolkit can add masks)."""
    dst.mkdir(parents=True, exist_ok=True)
    for p in src.iterdir():
        q = dst / p.name
        if p.is_dir() and p.name not in ("models", "models_eval", "rgb", "depth", "gray", "mask", "mask_visib"):
            _link_copy(p, q)
        elif not q.exists():
            q.symlink_to(p.resolve())


def _toolkit(root: Path, script: str, *args: str) -> float:
    tk, py = Path(os.environ["BOP_TOOLKIT_DIR"]), os.environ["BOP_TOOLKIT_PYTHON"]
    return _timed([py, str(SHIM), str(root), f"scripts/{script}", *args], cwd=tk)


def _ours(root: Path, dataset: str, files: list[Path], task: str, eval_path: Path) -> float:
    cmd = [sys.executable, "-m", "bopbench.pipelines.cli", "eval", "--bop-root", str(root), "--dataset", dataset,
           "--task", task, "--eval-path", str(eval_path), "--results", *map(str, files)]
    return _timed(cmd)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bop-root", type=Path, required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--segmenters", default=None, help="default: every segmenter with a detections file")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_coco_eval"))
    a = ap.parse_args(argv)
    from bopbench.datasets.bop import BopDataset

    src = BopDataset.open(a.bop_root, a.dataset)
    segs = a.segmenters.split(",") if a.segmenters else src.find_segmenters()
    files = [src.default_detections(s) for s in segs]
    shutil.rmtree(a.work, ignore_errors=True)
    root = a.work / "root"
    _link_copy(src.path, root / src.name)
    split = ["--dataset", src.name, "--dataset_split", src.split.split("_")[0]]
    prep = {}
    if not any((src.scene_path(s) / "mask_visib").is_dir() for s in src.scene_ids):
        prep["toolkit calc_gt_masks.py"] = _toolkit(root, "calc_gt_masks.py", *split)
    for p in (root / src.name / src.split).glob("*/scene_gt_coco*.json"):
        p.unlink()  # a link to a shipped file: the toolkit writes its own
    prep["toolkit calc_gt_coco.py"] = _toolkit(root, "calc_gt_coco.py", *split)
    res_dir = a.work / "results"
    res_dir.mkdir()
    for f in files:
        shutil.copyfile(f, res_dir / f.name)
    rows = []
    for ann, task in (("segm", "segmentation"), ("bbox", "detection2d")):
        t_tk = _toolkit(root, "eval_bop22_coco.py", f"--results_path={res_dir}", f"--eval_path={a.work / 'tk'}",
                        f"--ann_type={ann}", f"--result_filenames={','.join(f.name for f in files)}")
        t_ours = _ours(root, src.name, [res_dir / f.name for f in files], task, a.work / "ours")
        t_own_gt = _ours(a.bop_root, src.name, files, task, a.work / "ours-own-gt")
        rows.append((ann, t_tk, t_ours, t_own_gt, _in_process(root, src.name, res_dir, files, task)))
    _report(a, src, segs, files, prep, rows)


def _in_process(root: Path, name: str, res_dir: Path, files: list[Path], task: str) -> float:
    """Seconds of :func:`evaluate_coco` on every file, in this process (no start-up, no imports)."""
    from bopbench.datasets.bop import BopDataset
    from bopbench.evaluation.coco_eval import evaluate_coco

    t0 = time.perf_counter()
    ds = BopDataset.open(root, name)
    for f in files:
        evaluate_coco(ds, res_dir / f.name, task)
    return time.perf_counter() - t0


def _report(a, src, segs, files, prep, rows) -> None:
    from bopbench.evaluation.coco_eval import scores_file_name

    print(f"dataset {src.path} ({len(segs)} detections files: {', '.join(segs)}); load: {os.getloadavg()[0]:.2f}")
    for k, v in prep.items():
        print(f"GT preparation: {k}: {v:.1f} s")
    for ann, t_tk, t_ours, t_own, t_in in rows:
        print(f"\n{ann}: wall time of all files: toolkit {t_tk:.1f} s, bopbench {t_ours:.1f} s "
              f"(in process: {t_in:.2f} s; on the source, its own GT: {t_own:.1f} s)")
        for f in files:
            name = f.name.split(".")[0]
            read = lambda d: json.loads((a.work / d / name / scores_file_name(ann)).read_text())  # noqa: E731
            tk, ours, own = read("tk"), read("ours"), read("ours-own-gt")
            same = (a.work / "tk" / name / scores_file_name(ann)).read_bytes() == \
                (a.work / "ours" / name / scores_file_name(ann)).read_bytes()
            print(f"  {name}: AP toolkit {tk['AP']:.4f} bopbench {ours['AP']:.4f} (file bytes equal: {same}); "
                  f"AP50 {tk['AP50']:.4f}/{ours['AP50']:.4f}; AR100 {tk['AR100']:.4f}/{ours['AR100']:.4f}; "
                  f"bopbench with its own GT: AP {own['AP']:.4f} AR100 {own['AR100']:.4f}")


if __name__ == "__main__":
    main()
