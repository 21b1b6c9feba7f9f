"""Shared settings and helpers of the pipeline tests (a uniquely named module: several test
folders have a conftest.py, so ``from conftest import ...`` would pick the wrong one)."""
from __future__ import annotations

import shutil
from pathlib import Path

from bopbench.datasets.results import read_results_csv

# A reduced FreeZeV2 for fast tests with the real stages (accuracy is not asserted with it).
FAST = ["matching.ransac_iterations=500", "query.n_points=800", "query.icosphere_subdivisions=1",
        "query.min_views=4", "target.n_dense_points=800"]
# Images of the tiny synthetic dataset the real-stage tests run on (of 6).
LIMIT = 4
ONLINE = ("target_features", "matching", "refinement", "nms")
STAGES = ("ingestion", "query_caching", *ONLINE)


def poses(path: Path) -> list[tuple]:
    """A results CSV without its time column (compute seconds differ from run to run), sorted."""
    return sorted((e.scene_id, e.im_id, e.obj_id, e.score, tuple(e.R.ravel()), tuple(e.t))
                  for e in read_results_csv(path))


def copy_cache(src: Path, dst: Path, stages: tuple[str, ...] | None = None) -> Path:
    """Copy a cache folder (or only some stages' entries) so that a test can change it."""
    dst.mkdir(parents=True, exist_ok=True)
    for d in Path(src).iterdir():
        if d.is_dir() and (stages is None or d.name in stages):
            shutil.copytree(d, dst / d.name)
    return dst


def ran(run) -> dict[str, list[str]]:
    """Stage → sorted keys of the nodes that computed (ok or not) in this invocation."""
    out: dict[str, list[str]] = {}
    for k, m in run.metas.items():
        if m.get("ran"):
            out.setdefault(m["stage"], []).append(k)
    return {s: sorted(v) for s, v in out.items()}


def entries(cache_dir: Path) -> dict[str, int]:
    """Stage → number of committed cache entries."""
    from bopbench.pipelines.cache import Cache

    return {s: d["entries"] for s, d in Cache(cache_dir).info().items()}
