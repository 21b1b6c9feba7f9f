"""How far the pipeline's poses and scores move between CPUs, measured on one machine.

Runs ``bopbench run`` once per emulated CPU (:data:`bopbench.core.cpu_dispatch.EMULATED_CPUS`: numpy,
OpenBLAS, PyTorch, numba, llvmpipe and OpenCV made to take another CPU's code paths), each with a
fresh cache, on the same dataset, ensembles and config, and compares every ensemble's results with
the first CPU's: AR (AR_VSD, AR_MSSD, AR_MSPD), the share of poses identical to the last bit, and
the largest rotation / translation / score differences of the poses of one target::

    python benchmarks/cross_cpu.py --dataset synth --bop-root data/synth-default --config freezev2-fast \\
        --cpus native,x86-64-baseline --out /tmp/cross-cpu [--ensembles 'tight;noisy'] [--limit-images N]
"""
from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bopbench.core.cpu_dispatch import EMULATED_CPUS, emulated_env


def run_under(cpu: str, args, out: Path) -> float:
    """``bopbench run`` under one emulated CPU into ``out/<cpu>``; its wall seconds."""
    cmd = [sys.executable, "-m", "bopbench.pipelines.cli", "run", "--dataset", args.dataset, "--bop-root",
           str(args.bop_root), "--config", args.config, "--out", str(out / cpu), "--cache", str(out / f"{cpu}-cache"),
           "--no-track", "--no-progress", "--bootstrap", "0"]
    if args.ensembles:
        cmd += ["--ensembles", args.ensembles]
    if args.limit_images:
        cmd += ["--limit-images", str(args.limit_images)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=emulated_env(cpu), capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"{cpu}: bopbench run failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    return time.perf_counter() - t0


def results(folder: Path) -> dict[str, tuple[list[dict], dict]]:
    """``{ensemble folder: (CSV rows, evaluation scores)}`` of one run's output folder."""
    out = {}
    for path in sorted(folder.rglob("*.csv")):
        ev = path.parent / "evaluation.json"
        scores = json.loads(ev.read_text()) if ev.is_file() else {}
        out[path.parent.name] = (list(csv.DictReader(path.open())), scores)
    return out


def pose_differences(a: list[dict], b: list[dict]) -> dict[str, float]:
    """Identical rows and the largest differences between the poses of the same (image, object,
    rank) in two results CSVs."""
    def by_target(rows):
        groups: dict = {}
        for r in rows:
            groups.setdefault((r["scene_id"], r["im_id"], r["obj_id"]), []).append(r)
        return {k: sorted(v, key=lambda r: -float(r["score"])) for k, v in groups.items()}

    ga, gb = by_target(a), by_target(b)
    same = total = 0
    d_rot, d_t, d_s = [0.0], [0.0], [0.0]
    for k in set(ga) | set(gb):
        ra, rb = ga.get(k, []), gb.get(k, [])
        total += max(len(ra), len(rb))
        for x, y in zip(ra, rb):
            same += all(x[c] == y[c] for c in ("score", "R", "t"))
            Ra, Rb = (np.array(r["R"].split(), float).reshape(3, 3) for r in (x, y))
            cos = np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1.0, 1.0)
            d_rot.append(float(np.degrees(np.arccos(cos))))
            d_t.append(float(np.linalg.norm(np.array(x["t"].split(), float) - np.array(y["t"].split(), float))))
            d_s.append(abs(float(x["score"]) - float(y["score"])))
    return {"rows": total, "identical": same, "max_rot_deg": max(d_rot), "max_t_mm": max(d_t),
            "max_score": max(d_s), "n_rot_over_1deg": sum(v > 1.0 for v in d_rot)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--bop-root", type=Path, required=True)
    ap.add_argument("--config", default="freezev2-fast")
    ap.add_argument("--ensembles", default=None)
    ap.add_argument("--limit-images", type=int, default=None)
    ap.add_argument("--cpus", default="native,x86-64-baseline", help=f"from {', '.join(EMULATED_CPUS)}")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    cpus = args.cpus.split(",")
    seconds = {cpu: run_under(cpu, args, args.out) for cpu in cpus}
    ref = results(args.out / cpus[0])
    keys = ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD")
    report = {"command": " ".join(sys.argv), "seconds": seconds, "ensembles": {}}
    print(f"{'ensemble':<24} {'cpu':<18} " + " ".join(f"{k:>8}" for k in keys)
          + "  identical poses  max rot (deg)  max t (mm)  targets moved > 1 deg")
    for ens, (rows0, ev0) in ref.items():
        for cpu in cpus:
            rows, ev = results(args.out / cpu).get(ens, ([], {}))
            d = pose_differences(rows0, rows)
            report["ensembles"].setdefault(ens, {})[cpu] = {**{k: ev.get(k) for k in keys}, **d}
            print(f"{ens:<24} {cpu:<18} " + " ".join(f"{ev.get(k, float('nan')):8.4f}" for k in keys)
                  + f"  {d['identical']:>5} of {d['rows']:<6} {d['max_rot_deg']:13.3g}  {d['max_t_mm']:10.3g}"
                  f"  {d['n_rot_over_1deg']}")
    (args.out / "cross_cpu.json").write_text(json.dumps(report, indent=1))
    print(f"seconds per run: {seconds}; written {args.out / 'cross_cpu.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
