"""Tracking against an ``mlflow server`` over HTTP: two benches in two processes at once, artifacts through the
server, the report and ``compare`` read back from it.

The test starts a real ``mlflow server`` on 127.0.0.1 (SQLite backend store, artifacts served by the
server: ``--artifacts-destination``; MLflow 3.18 needs ``MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false``
and ``--workers 1``) and stops it by its process group id. The benches run the stand-in stages.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.request
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
BENCH = textwrap.dedent("""
    import sys
    sys.path.insert(0, {here!r})
    from pathlib import Path
    from toy_stages import TOY_REGISTRY
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.run import RunOptions, run_benchmark

    root, d, uri = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
    opts = RunOptions(dataset="mini", bop_root=root, ensembles=[("sa",), ("sa", "sb")], cfg=build_config(),
                      out_dir=d / "out", cache_dir=d / "cache", registry=TOY_REGISTRY, evaluate=True,
                      metrics=("mssd", "mspd"), bootstrap=20, tracking_uri=uri, experiment="srv", threads=1,
                      progress=False, run_name=d.name)
    run = run_benchmark(opts)
    assert run.tracking_error is None, run.tracking_error
    print(run.parent_run_id)
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def server(tmp_path):
    """``http://127.0.0.1:PORT`` of a fresh ``mlflow server`` (stopped after the test)."""
    port = _free_port()
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    proc = subprocess.Popen([sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
                             "--workers", "1", "--backend-store-uri", f"sqlite:///{tmp_path / 'server.db'}",
                             "--artifacts-destination", str(tmp_path / "served-artifacts")],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("mlflow server did not start") from None
                time.sleep(0.5)
        yield uri
    finally:
        os.killpg(proc.pid, signal.SIGTERM)  # the server and its worker: the group this test started
        proc.wait(timeout=30)


def test_two_parallel_benches_on_a_server(server, tmp_path):
    from mlflow.tracking import MlflowClient
    from toy_stages import add_mini_gt, make_mini_dataset

    from bopbench.reports.runs import download_results_csv

    mini_root = make_mini_dataset(tmp_path / "bop", n_images=4)
    add_mini_gt(mini_root, "mini", {(1, 1), (2, 2)})  # evaluated: AR and the matches compare reads
    script = tmp_path / "bench.py"
    script.write_text(BENCH.format(here=str(HERE)))
    procs = [subprocess.Popen([sys.executable, str(script), str(mini_root), str(tmp_path / f"bench{i}"), server],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in (1, 2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    parents = [o[0].strip().splitlines()[-1] for o in outs]

    client = MlflowClient(server)
    exp = client.get_experiment_by_name("srv")
    assert exp.artifact_location.startswith("mlflow-artifacts:")  # artifacts go through the server
    runs = client.search_runs([exp.experiment_id])
    children = [r for r in runs if r.data.tags.get("bopbench.role") == "child"]
    assert sorted(r.info.run_id for r in runs if r.data.tags.get("bopbench.role") == "parent") == sorted(parents)
    assert len(children) == 4 and all(r.info.status == "FINISHED" for r in runs)  # no run lost
    for r in children:
        i = parents.index(r.data.tags["mlflow.parentRunId"]) + 1
        local = next((tmp_path / f"bench{i}" / "out").rglob(f"*{r.data.tags['ensemble']}_mini-test.csv"))
        got = download_results_csv(server, r.info.run_id, tmp_path / "dl" / r.info.run_id)
        assert got.read_bytes() == local.read_bytes()
        assert "AR" in r.data.metrics
    _report_and_compare(server, children, tmp_path)


def _report_and_compare(server: str, children, tmp_path: Path) -> None:
    """The report and ``compare`` read the runs back through the server."""
    from bopbench.pipelines.cli import main
    from bopbench.reports.build import build_report

    index = build_report(server, "srv", out_dir=tmp_path / "report", n_overlays=0)
    assert index.is_file() and all(r.info.run_id in index.read_text() for r in children)
    a, b = (r.info.run_id for r in children if r.data.tags["ensemble"] == "sa")
    assert main(["compare", a, b, "--tracking-uri", server, "--experiment", "srv", "--json"]) == 0
