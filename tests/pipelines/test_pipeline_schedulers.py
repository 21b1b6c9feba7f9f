"""A run killed half-way resumes from the cache, with the stand-in stages (fast, exact counts).

The same with the real stages, through the `bopbench` process, and the threaded scheduler vs a
2-worker LocalCluster vs a real `dask scheduler` + `dask worker`, are in test_pipeline_real.py."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bopbench.datasets.results import read_results_csv
from bopbench.pipelines.cache import Cache
from bopbench.pipelines.run import run_benchmark



def _poses(path):
    """The CSV without its time column (seconds differ from run to run)."""
    return sorted((e.scene_id, e.im_id, e.obj_id, e.score, tuple(e.R.ravel()), tuple(e.t)) for e in read_results_csv(path))


RUNNER = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from toy_stages import TOY_REGISTRY
from bopbench.pipelines.config import build_config
from bopbench.pipelines.run import RunOptions, run_benchmark
run_benchmark(RunOptions(dataset="mini", bop_root=Path({root!r}), ensembles=[("sa",)], cfg=build_config(),
              out_dir=Path({out!r}), cache_dir=Path({cache!r}), registry=TOY_REGISTRY, evaluate=False,
              track=False, progress=False, threads=1))
"""


@pytest.mark.timeout(120)
def test_killed_run_resumes(toy_opts, mini_root, tmp_path):
    full = run_benchmark(toy_opts(cache_dir=tmp_path / "ref", out_dir=tmp_path / "oref"))
    cache_dir = tmp_path / "cache"
    script = RUNNER.format(tests=str(Path(__file__).parent), root=str(mini_root), out=str(tmp_path / "o1"),
                           cache=str(cache_dir))
    proc = subprocess.Popen([sys.executable, "-c", script], env=dict(os.environ, TOY_SLEEP="0.25"))
    nms_dir = cache_dir / "nms"
    t0 = time.time()
    while time.time() - t0 < 90:
        if nms_dir.is_dir() and len(list(nms_dir.glob("*.json"))) >= 3:
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = {s: d["entries"] for s, d in Cache(cache_dir).info().items()}
    assert 2 <= done_before["nms"] <= 4, done_before  # killed after about half of the 6 images

    resumed = run_benchmark(toy_opts(cache_dir=cache_dir, out_dir=tmp_path / "o2"))
    assert _poses(resumed.results[0].csv_path) == _poses(full.results[0].csv_path)
    # only the missing nodes recomputed: per stage, the nodes that ran = all - those cached before
    total = {s: d["entries"] for s, d in Cache(tmp_path / "ref").info().items()}
    ran = {}
    for m in resumed.metas.values():
        ran[m["stage"]] = ran.get(m["stage"], 0) + bool(m["ran"])
    for stage in ("ingestion", "query_caching", "target_features", "matching", "refinement", "nms"):
        assert ran.get(stage, 0) == total[stage] - done_before.get(stage, 0), stage
    assert ran["nms"] >= 2
    assert {s: d["entries"] for s, d in Cache(cache_dir).info().items()} == total
