"""The DAG with the real FreeZeV2 stages on the tiny synthetic dataset (reduced settings, FAST).

Fill / read back / change one input, asserting exactly which nodes ran; the same CSV on the
threaded scheduler, a 2-worker LocalCluster and a real ``dask scheduler`` + ``dask worker``
on loopback; a killed run that resumes; a bad image; the ``bopbench run`` options.
The cold reference run is the session fixture ``real_ref`` (conftest.py).
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from pipelines_helpers import FAST, LIMIT, ONLINE, copy_cache, entries, poses, ran

from bopbench.pipelines.cli import main
from bopbench.pipelines.config import build_config
from bopbench.pipelines.run import run_benchmark

BIN = Path(sys.executable).parent


def _opts(ref, tmp_path, **kw):
    """The reference run's options on a copy of its cache, without evaluation and tracking."""
    base = dict(out_dir=tmp_path / "out", evaluate=False, track=False)
    base.update(kw)
    if "cache_dir" not in kw:
        base["cache_dir"] = copy_cache(ref.opts.cache_dir, tmp_path / "cache")
    return dataclasses.replace(ref.opts, **base)


def _computed(run, stage):
    """Keys of the nodes of ``stage`` that did work (not skipped because their candidate was)."""
    return {k for k, m in run.metas.items() if m["stage"] == stage and not m.get("skipped")}


class TestFillReadChange:
    def test_cold_run_computes_each_node_once(self, real_ref):
        run = real_ref.run
        tight, union = run.results
        assert run.tracking_error is None and not tight.failed and not union.failed
        r = ran(run)
        every = {s: tight.node_keys(s) | union.node_keys(s) for s in ONLINE}
        # every node of both ensembles ran, once (a skipped candidate's matching/refinement: no work)
        assert set(r["target_features"]) == every["target_features"]
        for stage in ("matching", "refinement"):
            assert set(r[stage]) == every[stage] & _computed(run, stage), stage
        assert set(r["nms"]) == every["nms"] and len(r["nms"]) == 2 * LIMIT
        # tight's masks are part of the union: their nodes are shared, not computed twice
        for stage in ("target_features", "matching", "refinement"):
            assert tight.node_keys(stage) < union.node_keys(stage), stage
        assert r["ingestion"] and len(r["ingestion"]) == 2 and len(r["query_caching"]) == 3
        assert len(tight.node_keys("matching")) < len(union.node_keys("matching"))
        assert run.results[0].metrics["cache_hits"] == 0
        assert len(poses(tight.csv_path)) > 0

    def test_warm_k_changed_new_segmenter(self, real_ref, tmp_path):
        ref = real_ref.run
        tight, union = ref.results
        # read back: nothing runs, the same CSV bytes (the time column is the stored compute time)
        opts = _opts(real_ref, tmp_path)
        warm = run_benchmark(opts)
        assert ran(warm) == {}
        assert [r.csv_path.read_text() for r in warm.results] == list(real_ref.csv_text.values())
        assert warm.results[0].metrics["cache_misses"] == 0

        # matching.k changed: matching, refinement and NMS recompute; query caches and target features reused
        run_k = run_benchmark(dataclasses.replace(opts, cfg=build_config("freezev2", FAST + ["matching.k=1"])))
        new = {s: run_k.results[0].node_keys(s) | run_k.results[1].node_keys(s) for s in ONLINE}
        assert new["target_features"] == union.node_keys("target_features")
        r = ran(run_k)
        assert set(r) == {"matching", "refinement", "nms"}
        for stage in ("matching", "refinement", "nms"):
            assert set(r[stage]) == new[stage] & _computed(run_k, stage), stage
            assert not new[stage] & (tight.node_keys(stage) | union.node_keys(stage)), stage

        # a new segmenter: its ingestion, the nodes of its own masks, the NMS of the images it adds masks to
        run_s = run_benchmark(dataclasses.replace(opts, ensembles=[("tight", "noisy")]))
        ens = run_s.results[0]
        r = ran(run_s)
        assert [run_s.metas[k]["unit"] for k in r["ingestion"]] == ["noisy"]
        assert "query_caching" not in r
        added = ens.node_keys("target_features") - tight.node_keys("target_features")
        assert added and set(r["target_features"]) == added
        assert all("noisy" in run_s.metas[k]["cand"] for k in added)
        for stage in ("matching", "refinement"):
            assert set(r.get(stage, [])) == (ens.node_keys(stage) - tight.node_keys(stage)) & _computed(run_s, stage)
        changed = {im for im, ik in ens.image_keys.items() if ik.candidates != tight.image_keys[im].candidates}
        assert changed and {tuple(run_s.metas[k]["unit"]) for k in r["nms"]} == changed
        assert len(r["nms"]) == len(changed)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs) -> None:
    """Stop the processes this test started, by their PIDs (TERM, then KILL)."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


@pytest.mark.timeout(400)
def test_threaded_localcluster_remote_cluster_identical_csv(real_ref, tmp_path):
    want = real_ref.poses["tight"]
    offline = ("ingestion", "query_caching", "candidates")  # the online nodes all run on the cluster

    lc = run_benchmark(_opts(real_ref, tmp_path / "lc", ensembles=[("tight",)], workers=2,
                             cache_dir=copy_cache(real_ref.opts.cache_dir, tmp_path / "lc" / "cache", offline)))
    assert poses(lc.results[0].csv_path) == want
    assert set(ran(lc)) == set(ONLINE)
    assert set(ran(lc)["nms"]) == real_ref.run.results[0].node_keys("nms")

    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", "127.0.0.1:0"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", addr, "--nthreads", "1", "--nworkers", "1",
                                       "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0", "--no-nanny"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(addr, timeout=60) as c:
            c.wait_for_workers(1, timeout=60)
            worker_pids = set(c.run(os.getpid).values())
        assert worker_pids == {procs[1].pid}  # the work runs in the `dask worker` process
        rem = run_benchmark(_opts(real_ref, tmp_path / "rem", ensembles=[("tight",)], scheduler=addr,
                                  cache_dir=copy_cache(real_ref.opts.cache_dir, tmp_path / "rem" / "cache", offline)))
        assert poses(rem.results[0].csv_path) == want
        assert set(ran(rem)["nms"]) == real_ref.run.results[0].node_keys("nms")
    finally:
        _stop(procs[::-1])


def _run_args(ref, cache: Path, out: Path, *extra: str) -> list[str]:
    return ["run", "--dataset", "synth", "--bop-root", str(ref.opts.bop_root), "--limit-images", str(LIMIT),
            "--no-progress", "--out", str(out), "--cache", str(cache), "--set", *FAST, *extra]


@pytest.mark.timeout(300)
def test_killed_run_resumes_with_the_same_csv(real_ref, tmp_path):
    cache = copy_cache(real_ref.opts.cache_dir, tmp_path / "cache", ("query_caching",))
    args = _run_args(real_ref, cache, tmp_path / "o1", "--segmentation", "tight", "--threads", "1",
                     "--no-eval", "--no-track")
    proc = subprocess.Popen([str(BIN / "bopbench"), *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while time.time() - t0 < 240 and proc.poll() is None:
            if len(list((cache / "nms").glob("*.json"))) >= LIMIT // 2:
                break
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)  # kill the run process after half its images
        proc.wait()
    before = entries(cache)
    assert LIMIT // 2 <= before["nms"] < LIMIT, before

    from bopbench.pipelines import run as run_mod

    captured = {}
    orig = run_mod.run_benchmark

    def spy(opts, tracker=None):
        captured["run"] = orig(opts, tracker)
        return captured["run"]
    run_mod.run_benchmark = spy
    try:
        assert main(_run_args(real_ref, cache, tmp_path / "o2", "--segmentation", "tight", "--no-eval",
                              "--no-track")) == 0
    finally:
        run_mod.run_benchmark = orig
    resumed = captured["run"]
    assert poses(resumed.results[0].csv_path) == real_ref.poses["tight"]
    after = entries(cache)
    r = ran(resumed)
    for stage in ("ingestion", "query_caching", *ONLINE):
        assert len(r.get(stage, [])) == after.get(stage, 0) - before.get(stage, 0), stage  # only the missing ones
    assert after["nms"] == LIMIT and "query_caching" not in r


@pytest.mark.timeout(300)
def test_bad_image_recorded_run_goes_on(real_ref, tmp_path, capsys):
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.writer import write_depth_png

    root = tmp_path / "bop"
    shutil.copytree(real_ref.opts.bop_root / "synth", root / "synth")
    ds = BopDataset.open(root, "synth")
    scene_id, im_id = sorted((s, i) for s in ds.scene_ids for i in ds.image_ids(s))[1]
    depth_file = ds.depth_file(scene_id, im_id)
    write_depth_png(depth_file, np.zeros_like(ds.depth_mm(scene_id, im_id)), ds.camera(scene_id, im_id).depth_scale)

    cache = copy_cache(real_ref.opts.cache_dir, tmp_path / "cache", ("query_caching",))
    args = ["run", "--dataset", "synth", "--bop-root", str(root), "--segmentation", "tight", "--limit-images", "2",
            "--metrics", "mssd,mspd", "--no-track", "--no-progress", "--out", str(tmp_path / "out"),
            "--cache", str(cache), "--set", *FAST]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "1 of 2 images failed" in err and "exit 1" in err and "depth" in err.lower()
    out = tmp_path / "out" / "synth" / "freezev2" / "tight"
    failures = json.loads((out / "failures.json").read_text())
    assert list(failures) == [f"{scene_id}/{im_id}"] and "depth" in failures[f"{scene_id}/{im_id}"].lower()
    got = poses(out / "freezev2-tight_synth-test.csv")
    assert got and {e[:2] for e in got} == {(1, 0)}  # the other image went on to the CSV and the evaluation
    assert got == [e for e in real_ref.poses["tight"] if e[:2] == (1, 0)]  # its rows as in the good dataset
    # the failed image is scored as no estimates (its instances missed), not dropped from the evaluation
    from bopbench.datasets.results import read_results_csv
    from bopbench.evaluation import evaluate

    both = sorted((s, i) for s in ds.scene_ids for i in ds.image_ids(s))[:2]
    ests = read_results_csv(out / "freezev2-tight_synth-test.csv")
    ar = json.loads((out / "evaluation.json").read_text())["AR"]
    kw = dict(metrics=("mssd", "mspd"), progress=False)
    assert ar == pytest.approx(evaluate(ds, ests, images=both, **kw)["AR"], abs=1e-12)
    assert 0 < ar < evaluate(ds, ests, images=[(1, 0)], **kw)["AR"]
    assert main(args + ["--allow-failures"]) == 0


@pytest.mark.timeout(300)
def test_run_cli_ensembles_detections(real_ref, tmp_path, capsys):
    det = tmp_path / "my_bloated.json"
    shutil.copy(real_ref.opts.bop_root / "synth" / "detections" / "bloated" / "bloated_synth-test.json", det)
    cache = copy_cache(real_ref.opts.cache_dir, tmp_path / "cache")
    args = _run_args(real_ref, cache, tmp_path / "out", "--ensembles", "tight;bloated;tight,bloated",
                     "--detections", f"bloated={det}", "--no-track", "--metrics", "mssd")
    args[args.index("--limit-images") + 1] = "2"
    assert main(args) == 0
    out = capsys.readouterr().out
    rows = [ln.split()[0] for ln in out.splitlines() if ln.startswith(("tight", "bloated"))]
    assert rows == ["tight", "bloated", "tight+bloated"]
    base = tmp_path / "out" / "synth" / "freezev2"
    for label in ("tight", "bloated", "tight+bloated"):
        assert (base / label / f"freezev2-{label}_synth-test.csv").is_file()
    first2 = sorted({e[:2] for e in real_ref.poses["tight"]})[:2]
    assert poses(base / "tight" / "freezev2-tight_synth-test.csv") == [e for e in real_ref.poses["tight"] if e[:2] in first2]

    bad = _run_args(real_ref, cache, tmp_path / "out", "--segmentation", "bloated", "--no-track",
                    "--detections", f"bloated={tmp_path / 'nope.json'}")
    assert main(bad) == 2
    assert "nope.json: file not found" in capsys.readouterr().err


@pytest.mark.timeout(300)
def test_detection_task_end_to_end(real_ref, tmp_path, capsys):
    """BOP24 6D detection: M = 100 masks above tau_mask, no instance counts, AP instead of AR."""
    cache = copy_cache(real_ref.opts.cache_dir, tmp_path / "cache", ("query_caching",))
    args = _run_args(real_ref, cache, tmp_path / "out", "--segmentation", "tight", "--task", "detection",
                     "--no-track", "--metrics", "mssd,mspd")
    args[args.index("--limit-images") + 1] = "1"
    assert main(args) == 0
    assert "AP_MSSD" in capsys.readouterr().out
    out = tmp_path / "out" / "synth" / "freezev2-detection" / "tight"
    ev = json.loads((out / "evaluation.json").read_text())
    assert "AR" not in ev and ev["AP"] > 0  # some pose is right; its value is recomputed below
    assert ev["AP"] == pytest.approx((ev["AP_MSSD"] + ev["AP_MSPD"]) / 2, abs=1e-12)
    csv = out / "freezev2-tight_synth-test.csv"
    assert poses(csv)
    # the stored AP is BOP24's of the written estimates on that image
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import read_results_csv
    from bopbench.evaluation import evaluate

    ds = BopDataset.open(real_ref.opts.bop_root, "synth")
    first = sorted((s, i) for s in ds.scene_ids for i in ds.image_ids(s))[:1]
    again = evaluate(ds, read_results_csv(csv), metrics=("mssd", "mspd"), task="detection", images=first,
                     progress=False)
    assert ev["AP"] == pytest.approx(again["AP"], abs=1e-12) and ev["AP_MSSD"] == pytest.approx(again["AP_MSSD"])
