"""GPU-aware scheduling: the nodes that run on ``backends.device=cuda`` ask for the ``GPU`` resource and only
a worker that declares it takes them; the results equal the threaded scheduler's.

On the CPU: a real ``dask scheduler`` and two ``dask worker`` processes, one started with
``--resources GPU=1``, run the stand-in stages (toy_stages: they ignore the device) with a config
that says ``cuda``, so the annotation is the one a GPU run carries.
"""
from __future__ import annotations

import dataclasses
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from pipelines_helpers import poses

from bopbench.core.errors import ConfigError
from bopbench.pipelines.config import build_config
from bopbench.pipelines.gpu_resources import GPU_RESOURCE, device_stages, gpu_resources
from bopbench.pipelines.registry import REGISTRY
from bopbench.pipelines.run import run_benchmark

HERE = Path(__file__).resolve().parent


def _cuda(cfg):
    return dataclasses.replace(cfg, backends=dataclasses.replace(cfg.backends, device="cuda"))


def test_the_device_stages_are_those_whose_keys_hash_the_device():
    cfg = build_config()
    assert gpu_resources(cfg, REGISTRY) is None  # a CPU run carries no annotation
    assert device_stages(cfg, REGISTRY) == {"query_caching", "target_features", "matching"}
    rc = build_config("freezev2", ["refinement.render_compare=true"])
    assert device_stages(rc, REGISTRY) == {"query_caching", "target_features", "matching", "refinement"}
    res = gpu_resources(_cuda(cfg), REGISTRY)
    assert res("target_features-ab12") == {GPU_RESOURCE: 1} and res("nms-ab12") == {} and res("ingestion-ab") == {}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([sys.executable, "-m", *args], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)


@pytest.fixture
def cluster():
    """A ``dask scheduler`` with a CPU worker and a worker declaring ``GPU=1``: ``(address, gpu worker name)``."""
    addr = f"tcp://127.0.0.1:{_free_port()}"
    procs = [_start("distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", addr.rsplit(":", 1)[1],
                    "--no-dashboard")]
    worker = ("distributed.cli.dask_worker", addr, "--nthreads", "1", "--host", "127.0.0.1", "--no-dashboard",
              "--no-nanny")
    procs.append(_start(*worker, "--name", "cpu0"))
    procs.append(_start(*worker, "--name", "gpu0", "--resources", f"{GPU_RESOURCE}=1"))
    try:
        yield addr
    finally:
        for p in procs[::-1]:
            p.terminate()
            p.wait(timeout=30)


def test_gpu_nodes_run_on_the_gpu_worker_and_results_equal_threaded(toy_opts, cluster, tmp_path):
    from distributed import Client, get_task_stream

    cfg = _cuda(build_config())
    with Client(cluster, timeout=60) as c:
        c.wait_for_workers(2, timeout=60)
        names = {a: w["name"] for a, w in c.scheduler_info()["workers"].items()}
        with get_task_stream(c) as ts:
            dist = run_benchmark(toy_opts(cfg=cfg, scheduler=cluster, ensembles=[("sa",), ("sa", "sb")]))
        ran_on = {t["key"]: names[t["worker"]] for t in ts.data}
    threaded = run_benchmark(toy_opts(cfg=cfg, cache_dir=tmp_path / "cache2", out_dir=tmp_path / "out2",
                                      ensembles=[("sa",), ("sa", "sb")]))
    gpu = device_stages(cfg, REGISTRY)
    by_stage: dict[str, set[str]] = {}
    for key, name in ran_on.items():
        by_stage.setdefault(key.rsplit("-", 1)[0], set()).add(name)
    assert by_stage["target_features"] == by_stage["matching"] == by_stage["query_caching"] == {"gpu0"}
    assert set(by_stage) - gpu >= {"ingestion", "refinement", "nms"}  # the others ran too, wherever
    for a, b in zip(dist.results, threaded.results):
        assert poses(a.csv_path) == poses(b.csv_path)


def test_no_gpu_worker_is_an_error_not_a_wait(toy_opts, tmp_path):
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address="127.0.0.1:0") as lc:
        with pytest.raises(ConfigError, match="declare no GPU resource"):
            run_benchmark(toy_opts(cfg=_cuda(build_config()), scheduler=lc.scheduler_address))
