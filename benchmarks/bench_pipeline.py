"""Pipeline benchmark: what the node cache and the schedulers buy (``make perf``).

On the tiny synthetic dataset (generated in a temporary folder), the real FreeZeV2 stages with
the ``freezev2-fast`` preset (``BENCH_PIPELINE_PRESET`` to change it), no evaluation/tracking:

1. cold run, warm rerun, ``matching.k`` changed rerun: wall seconds and ratios to the cold run;
2. the ensembles a; b; c, then their union on the same cache: the union's extra cost;
3. the online stages of a; b; c on a LocalCluster of 1 and of 2 workers (query caches
   prefilled): image-ensembles per second and the 2-vs-1 throughput ratio;
4. seconds per image of each stage, and query caching seconds per object (cold run).

Measurements side by side in one process; nothing is asserted.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

STAGES = ("ingestion", "target_features", "matching", "refinement", "nms")


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def _ran(run) -> int:
    return sum(1 for m in run.metas.values() if m.get("ran"))


def main() -> None:
    from bopbench.datasets.synth import generate
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.run import RunOptions, run_benchmark

    preset = os.environ.get("BENCH_PIPELINE_PRESET", "freezev2-fast")
    tmp = Path(tempfile.mkdtemp(prefix="bench_pipeline_"))
    try:
        root = tmp / "bop"
        _, t_gen = _timed(lambda: generate(root, seed=0, preset="tiny"))
        cfg = build_config(preset)
        base = RunOptions(dataset="synth", bop_root=root, ensembles=[("tight",)], cfg=cfg, out_dir=tmp / "out",
                          cache_dir=tmp / "cache", evaluate=False, track=False, progress=False)
        print(f"tiny synthetic dataset ({t_gen:.1f} s to generate), preset {preset}, ensemble tight, "
              f"threaded scheduler ({os.cpu_count()} CPUs)")

        cold, t_cold = _timed(lambda: run_benchmark(base))
        warm, t_warm = _timed(lambda: run_benchmark(base))
        k_opts = dataclasses.replace(base, cfg=build_config(preset, [f"matching.k={1 if cfg.matching.k != 1 else 2}"]))
        krun, t_k = _timed(lambda: run_benchmark(k_opts))
        n_img = cold.results[0].n_images
        t_cold_online = cold.wall_seconds["online"]
        print(f"\n{'run':<22} {'wall s':>8} {'x cold':>7} {'online s':>9} {'x cold online':>14} {'nodes ran':>10}")
        for name, run, t in (("cold", cold, t_cold), ("warm rerun", warm, t_warm), ("matching.k changed", krun, t_k)):
            on = run.wall_seconds["online"]
            print(f"{name:<22} {t:8.2f} {t / t_cold:7.3f} {on:9.2f} {on / t_cold_online:14.3f} {_ran(run):10d}")

        ens_opts = dataclasses.replace(base, ensembles=[("tight",), ("bloated",), ("noisy",)])
        _, t_abc = _timed(lambda: run_benchmark(ens_opts))
        union_opts = dataclasses.replace(base, ensembles=[("tight",), ("bloated",), ("noisy",),
                                                          ("tight", "bloated", "noisy")])
        urun, t_u = _timed(lambda: run_benchmark(union_opts))
        print(f"\nadding ensembles bloated; noisy to the cache of tight: {t_abc:.2f} s; then the union "
              f"tight+bloated+noisy: {t_u:.2f} s ({_ran(urun)} nodes ran: its NMS only; "
              f"{t_u / max(t_abc, 1e-9):.3f} x)")

        # 1 vs 2 workers: the online stages of the 3 single-segmenter ensembles (offline nodes prefilled);
        # the wall time includes each worker loading its backends on its first node
        through = {}
        n_work = 0
        for n in (1, 2):
            cache = tmp / f"cache_w{n}"
            for stage in ("ingestion", "query_caching", "candidates"):
                shutil.copytree(tmp / "cache" / stage, cache / stage)
            run = run_benchmark(dataclasses.replace(ens_opts, cache_dir=cache, out_dir=tmp / f"out_w{n}", workers=n))
            n_work = 3 * n_img
            through[n] = n_work / run.wall_seconds["online"]
        print(f"\nLocalCluster online throughput ({n_work} image-ensembles): 1 worker {through[1]:.3f}/s, "
              f"2 workers {through[2]:.3f}/s, ratio 2/1 = {through[2] / through[1]:.2f}")

        m = cold.results[0].metrics
        print(f"\nseconds per image per stage (cold, {n_img} images):")
        for s in STAGES:
            print(f"  {s:<16} {m[f'sec_per_image_{s}']:8.3f}")
        print(f"  {'query caching':<16} {m['sec_per_object_query_caching']:8.3f} per object (offline)")
        print(f"  wall: query caching {cold.wall_seconds['query_caching']:.2f} s, online "
              f"{cold.wall_seconds['online']:.2f} s")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
