"""Threaded vs 2-worker LocalCluster vs a real `dask scheduler` + `dask worker` on loopback,
and a run killed half-way that resumes from the cache."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bopbench.datasets.results import read_results_csv
from bopbench.pipelines.cache import Cache
from bopbench.pipelines.run import run_benchmark

TESTS = str(Path(__file__).resolve().parent)
BIN = Path(sys.executable).parent


def _poses(path):
    """The CSV without its time column (seconds differ from run to run)."""
    return sorted((e.scene_id, e.im_id, e.obj_id, e.score, tuple(e.R.ravel()), tuple(e.t)) for e in read_results_csv(path))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.timeout(240)
def test_threaded_localcluster_remote_identical(toy_opts, tmp_path, monkeypatch):
    # the stand-in stages live in the tests folder: let worker processes import them
    monkeypatch.setenv("PYTHONPATH", TESTS + os.pathsep + os.environ.get("PYTHONPATH", ""))
    ref = run_benchmark(toy_opts(cache_dir=tmp_path / "c0", out_dir=tmp_path / "o0"))
    lc = run_benchmark(toy_opts(cache_dir=tmp_path / "c1", out_dir=tmp_path / "o1", workers=2))
    assert _poses(lc.results[0].csv_path) == _poses(ref.results[0].csv_path)
    assert len(_poses(ref.results[0].csv_path)) == 10
    assert sum(1 for m in lc.metas.values() if m["ran"] and m["ok"]) == \
        sum(1 for m in ref.metas.values() if m["ran"] and m["ok"])

    port = _free_port()
    env = dict(os.environ, DASK_DISTRIBUTED__WORKER__DAEMON="False")
    sched = subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                              "--dashboard-address", "127.0.0.1:0"], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    worker = subprocess.Popen([str(BIN / "dask"), "worker", f"tcp://127.0.0.1:{port}", "--nthreads", "1",
                               "--nworkers", "1", "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0",
                               "--no-nanny"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        from distributed import Client

        with Client(f"tcp://127.0.0.1:{port}", timeout=60) as c:
            c.wait_for_workers(1, timeout=60)
        rem = run_benchmark(toy_opts(cache_dir=tmp_path / "c2", out_dir=tmp_path / "o2",
                                     scheduler=f"tcp://127.0.0.1:{port}"))
        assert _poses(rem.results[0].csv_path) == _poses(ref.results[0].csv_path)
        assert rem.results[0].failed.keys() == ref.results[0].failed.keys() == {(1, 0)}
    finally:
        for p in (worker, sched):
            p.send_signal(signal.SIGTERM)
        for p in (worker, sched):
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


RUNNER = """
import sys
sys.path.insert(0, {tests!r})
from pathlib import Path
from toy_stages import ToyStages
from bopbench.pipelines.config import build_config
from bopbench.pipelines.run import RunOptions, run_benchmark
run_benchmark(RunOptions(dataset="mini", bop_root=Path({root!r}), ensembles=[("sa",)], cfg=build_config(),
              out_dir=Path({out!r}), cache_dir=Path({cache!r}), stages=ToyStages(), evaluate=False,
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
