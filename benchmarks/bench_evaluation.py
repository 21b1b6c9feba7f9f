"""Evaluation speed and memory: bopbench's BOP19 evaluation vs the official toolkit's
eval_bop19_pose.py, side by side, same CSV, same dataset, same number of workers.

    python benchmarks/bench_evaluation.py [--preset default|tiny] [--root DIR] [--workers N]
                                          [--memory-images 1000] [--no-toolkit]

- the dataset: the synthetic preset under ``--root`` (generated there when absent; default
  ``./data/synth-<preset>``, the folder ``make bench`` uses);
- the CSV: GT poses perturbed at random (``evaluation.perturb.perturbed_estimates``);
- each side runs in its own child process; wall time and peak resident memory (the child and
  its children) are measured; the toolkit runs when BOP_TOOLKIT_DIR / BOP_TOOLKIT_PYTHON are
  set (see docs/evaluation.md), and its scores are printed beside ours;
- memory for a large dataset: the scenes are replicated by symbolic links into a dataset of
  ``--memory-images`` images (real files, real evaluation of every image; 0 = skip).

Prints measurements only; asserts nothing about times.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _peak_rss_mb() -> float:
    """Peak resident memory (MB) of this process and of its waited-for children (Linux: kB)."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, kids) / 1024.0


def _child_ours(root: str, csv: str, workers: int, metrics: str) -> None:
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import read_results_table
    from bopbench.evaluation import evaluate

    t0 = time.perf_counter()
    ds = BopDataset.open(Path(root), "synth")
    res = evaluate(ds, read_results_table(csv, obj_ids=ds.obj_ids), metrics=metrics.split(","),
                   workers=workers, progress=False)
    out = {k: res.get(k) for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "mean_time", "n_evaluated", "n_renders")}
    out.update(seconds=time.perf_counter() - t0, peak_mb=_peak_rss_mb())
    print(json.dumps(out))


def _child_toolkit(root: str, csv: str, workers: int) -> None:
    from bopbench.evaluation.toolkit_ref import find_toolkit, run_toolkit

    tk, _ = find_toolkit()
    res = run_toolkit(tk, Path(root), Path(csv), workers=workers)
    res["peak_mb"] = _peak_rss_mb()
    print(json.dumps(res))


def _run_child(args: list[str]) -> dict:
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", EGL_PLATFORM="surfaceless")
    proc = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"child {args[0]} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def ensure_dataset(root: Path, preset: str, seed: int = 0) -> Path:
    if not (root / "synth" / "test_targets_bop19.json").is_file():
        from bopbench.datasets.synth import generate

        t0 = time.perf_counter()
        print(f"generating the {preset} synthetic dataset in {root} ...", flush=True)
        generate(root, seed=seed, preset=preset)
        print(f"  {time.perf_counter() - t0:.1f} s", flush=True)
    return root


def replicated_dataset(src_root: Path, dst_root: Path, n_images: int) -> int:
    """A dataset of about ``n_images`` images: the scenes of ``src_root/synth`` linked again under
    new scene ids (models, camera and targets rewritten). Returns the number of images."""
    src = src_root / "synth"
    dst = dst_root / "synth"
    (dst / "test").mkdir(parents=True)
    for name in ("models", "models_eval", "camera.json"):
        (dst / name).symlink_to(src / name)
    scenes = sorted(p for p in (src / "test").iterdir() if p.is_dir())
    per_scene = {p.name: len(json.loads((p / "scene_gt.json").read_text())) for p in scenes}
    t19 = json.loads((src / "test_targets_bop19.json").read_text())
    t24 = json.loads((src / "test_targets_bop24.json").read_text())
    out19, out24, n, sid = [], [], 0, 0
    while n < n_images:
        for p in scenes:
            sid += 1
            (dst / "test" / f"{sid:06d}").symlink_to(p)
            old = int(p.name)
            out19 += [dict(t, scene_id=sid) for t in t19 if t["scene_id"] == old]
            out24 += [dict(t, scene_id=sid) for t in t24 if t["scene_id"] == old]
            n += per_scene[p.name]
            if n >= n_images:
                break
    (dst / "test_targets_bop19.json").write_text(json.dumps(out19))
    (dst / "test_targets_bop24.json").write_text(json.dumps(out24))
    return n


def write_csv(root: Path, out_dir: Path, seed: int) -> Path:
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import write_results_csv
    from bopbench.evaluation.perturb import perturbed_estimates

    ds = BopDataset.open(root, "synth")
    return write_results_csv(out_dir / "bench_synth-test.csv", perturbed_estimates(ds, seed=seed))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", choices=("tiny", "default"), default="default")
    p.add_argument("--root", type=Path, default=None, help="BOP_ROOT holding synth/ (default ./data/synth-PRESET)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--memory-images", type=int, default=1000, help="images of the replicated dataset (0 = skip)")
    p.add_argument("--no-toolkit", action="store_true")
    a = p.parse_args([] if argv is None else argv)
    root = ensure_dataset((a.root or REPO / "data" / f"synth-{a.preset}").resolve(), a.preset)
    from bopbench.evaluation.toolkit_ref import find_toolkit

    with tempfile.TemporaryDirectory(prefix="bench_eval_") as tmp:
        tmp = Path(tmp)
        csv = write_csv(root, tmp, a.seed)
        n_rows = sum(1 for _ in csv.open()) - 1
        print(f"dataset {root / 'synth'}; CSV {n_rows} estimates (perturbed GT, seed {a.seed}); "
              f"workers {a.workers}", flush=True)
        ours = _run_child(["--child-ours", str(root), str(csv), str(a.workers), "vsd,mssd,mspd"])
        print(f"bopbench : {ours['seconds']:8.2f} s  peak {ours['peak_mb']:7.0f} MB  AR {ours['AR']:.6f} "
              f"(VSD {ours['AR_VSD']:.6f} MSSD {ours['AR_MSSD']:.6f} MSPD {ours['AR_MSPD']:.6f}) "
              f"{ours['n_renders']} renders", flush=True)
        tk, why = find_toolkit()
        if tk is None or a.no_toolkit:
            print(f"toolkit  : not run ({'--no-toolkit' if a.no_toolkit else why})")
        else:
            ref = _run_child(["--child-toolkit", str(root), str(csv), str(a.workers)])
            print(f"toolkit  : {ref['seconds']:8.2f} s  peak {ref['peak_mb']:7.0f} MB  AR "
                  f"{ref['bop19_average_recall']:.6f} (VSD {ref['bop19_average_recall_vsd']:.6f} MSSD "
                  f"{ref['bop19_average_recall_mssd']:.6f} MSPD {ref['bop19_average_recall_mspd']:.6f})")
            diff = max(abs(ours[k] - ref[f"bop19_average_recall{s}"]) for k, s in
                       (("AR", ""), ("AR_VSD", "_vsd"), ("AR_MSSD", "_mssd"), ("AR_MSPD", "_mspd")))
            print(f"speed-up : {ref['seconds'] / ours['seconds']:.1f}x faster than eval_bop19_pose.py "
                  f"(target >= 5x); max |AR difference| {diff:.2e}")
        if a.memory_images > 0:
            big = tmp / "big"
            n_img = replicated_dataset(root, big, a.memory_images)
            csv_big = write_csv(big, tmp / "bigcsv", a.seed)
            m = _run_child(["--child-ours", str(big), str(csv_big), str(a.workers), "vsd,mssd,mspd"])
            print(f"memory   : {n_img} images (scenes replicated by links), {m['n_evaluated']} estimates: "
                  f"{m['seconds']:.1f} s, peak {m['peak_mb']:.0f} MB (target < 2048 MB)")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child-ours":
        _child_ours(sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5])
    elif len(sys.argv) > 1 and sys.argv[1] == "--child-toolkit":
        _child_toolkit(sys.argv[2], sys.argv[3], int(sys.argv[4]))
    else:
        main(sys.argv[1:])
