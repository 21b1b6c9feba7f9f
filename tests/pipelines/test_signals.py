"""SIGINT and SIGTERM end a run KILLED with exit status 130 / 143, wherever they land.

A real run (the mini dataset, stand-in stages, tracked in a fresh SQLite store) is started in a
subprocess and sent the signal after a delay; the delays are spread over the run's whole length (start-up,
the store's creation, the nodes, the evaluation, the MLflow writes, the end), on the threaded
scheduler and on a LocalCluster. The killed runs go in a few lanes side by side (a run is mostly
waiting: each stand-in node sleeps), and the run length the delays are spread over is measured with
as many uninterrupted runs side by side, so a delay lands at the same fraction of a run. Every time: the exit status is the signal's, no tracked run is left
RUNNING, the runs are KILLED (or, for a signal after the last safe point, FINISHED and the
output says so), no exception was swallowed, and the cache has no torn entry; a rerun from that
cache completes and writes the same results as an uninterrupted run.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import textwrap
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from bopbench.core.store import store_lock
from bopbench.pipelines.cache import Cache

HERE = Path(__file__).resolve().parent

SCRIPT = textwrap.dedent("""
    import os, sys
    sys.path.insert(0, {here!r})
    from pathlib import Path
    from toy_stages import TOY_REGISTRY
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.interrupts import exit_process, run_stoppable
    from bopbench.pipelines.run import RunOptions, run_benchmark


    def work():
        root, d, workers = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
        opts = RunOptions(dataset="mini", bop_root=root, ensembles=[("sa",), ("sa", "sb")], cfg=build_config(),
                          out_dir=d / "out", cache_dir=d / "cache", registry=TOY_REGISTRY, evaluate=True,
                          track=True, threads=1, workers=workers or None,
                          tracking_uri=f"sqlite:///{{d / 'mlflow.db'}}", progress=False, bootstrap=0)
        print("started", flush=True)  # the handlers are in place
        run_benchmark(opts)
        return 0


    if __name__ == "__main__":  # LocalCluster workers import this file again
        os.environ["TOY_SLEEP"] = "0.15"  # each online node (the workers inherit it)
        exit_process(run_stoppable(work, "killed.py", exit_after=True))  # as the console command does
""")
N_DELAYS = 16  # threaded scheduler
N_DELAYS_CLUSTER = 4
LANES = 3  # runs side by side, threaded scheduler (a run uses about 10 s of CPU and waits as long again)
LANES_CLUSTER = 2  # a LocalCluster run starts worker processes: more CPU per run


def _start(mini_root, work: Path, workers: int) -> subprocess.Popen:
    script = work / "killed.py"
    script.write_text(SCRIPT.format(here=str(HERE)))
    return subprocess.Popen([sys.executable, str(script), str(mini_root), str(work), str(workers)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _statuses(work: Path) -> list[str]:
    uri = f"sqlite:///{work / 'mlflow.db'}"
    if not (work / "mlflow.db").exists():
        return []
    with store_lock(uri):
        c = MlflowClient(uri)
        exp = c.get_experiment_by_name("bopbench")
        return [r.info.status for r in c.search_runs([exp.experiment_id])] if exp else []


def _results(work: Path) -> dict[str, list[str]]:
    """The results CSVs' rows without their time column (node seconds differ from run to run)."""
    out = work / "out" / "mini"
    return {str(p.relative_to(out)): [r.rsplit(",", 1)[0] for r in p.read_text().splitlines()]
            for p in sorted(out.rglob("*.csv"))}


def _baseline(mini_root, work: Path, workers: int) -> tuple[float, dict]:
    work.mkdir()
    t0 = time.perf_counter()
    proc = _start(mini_root, work, workers)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    assert set(_statuses(work)) == {"FINISHED"}
    return time.perf_counter() - t0, _results(work)


def _killed_once(mini_root, work: Path, workers: int, delay: float, sig: int) -> str:
    """Start, signal after ``delay`` s, check the end state; what happened ('killed' / 'late' / 'done')."""
    work.mkdir()
    proc = _start(mini_root, work, workers)
    time.sleep(delay)
    if proc.poll() is not None:
        out, err = proc.communicate()
        assert proc.returncode == 0, err[-3000:]
        return "done"
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=300)
    where = f"{signal.Signals(sig).name} after {delay:.2f} s ({'cluster' if workers else 'threads'})"
    assert "Exception ignored" not in err, f"{where}: an exception was swallowed:\n{err[-3000:]}"
    if "started" not in out:  # the signal came before the handler was installed: Python's default action
        assert proc.returncode == -sig, (where, proc.returncode, err[-2000:])  # nothing was tracked yet
        return "before start"
    assert proc.returncode == 128 + sig, f"{where}: exit {proc.returncode}\n{err[-3000:]}"
    statuses = _statuses(work)
    assert "RUNNING" not in statuses, (where, statuses)
    late = "after the last safe point" in err
    assert set(statuses) <= ({"KILLED", "FINISHED"} if late else {"KILLED"}), (where, statuses, err[-2000:])
    report = Cache(work / "cache").verify() if (work / "cache").exists() else {"bad": {}, "orphans": []}
    assert not report["bad"] and not report["orphans"], (where, report)
    return "late" if late else "killed"


def _check_resume(mini_root, work: Path, workers: int, want: dict) -> None:
    """A rerun of a killed run's folder (cache and store) completes with the uninterrupted results."""
    (work / "killed.py").unlink()
    proc = _start(mini_root, work, workers)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    assert _results(work) == want


def _lane(mini_root, tmp_path: Path, workers: int, cases: list[int], n: int, length: float, want: dict) -> list:
    """The killed runs ``cases`` one after another; the resume check after the n/3-th and 2n/3-th."""
    seen = []
    for i in cases:
        delay = length * (i + 0.5) / n  # spread over the whole run
        sig = signal.SIGTERM if i % 2 == 0 else signal.SIGINT
        work = tmp_path / f"kill{i}"
        seen.append((i, _killed_once(mini_root, work, workers, delay, sig)))
        if i in (n // 3, 2 * n // 3) and seen[-1][1] == "killed":
            _check_resume(mini_root, work, workers, want)
    return seen


def _side_by_side(fn, args_list: list[tuple]) -> list:
    """``fn(*args)`` for each args at once (each in a thread: they wait on subprocesses); errors raise."""
    with ThreadPoolExecutor(len(args_list)) as pool:
        futures = [pool.submit(fn, *args) for args in args_list]
        return [f.result() for f in futures]


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("workers,n,lanes", [(0, N_DELAYS, LANES), (1, N_DELAYS_CLUSTER, LANES_CLUSTER)],
                         ids=["threads", "local-cluster"])
def test_signals_end_the_run_killed_wherever_they_land(mini_root, tmp_path, workers, n, lanes):
    baselines = _side_by_side(_baseline, [(mini_root, tmp_path / f"baseline{k}", workers) for k in range(lanes)])
    want = baselines[0][1]
    assert all(b[1] == want for b in baselines)  # uninterrupted runs side by side agree
    length = sum(b[0] for b in baselines) / lanes
    # lane k: cases k, k + lanes, ...: at any moment the lanes' delays lie in different parts of the run
    lanes_seen = _side_by_side(_lane, [(mini_root, tmp_path, workers, list(range(k, n, lanes)), n, length, want)
                                       for k in range(lanes)])
    seen = [what for _, what in sorted(sum(lanes_seen, []))]
    assert len(seen) == n
    assert seen.count("killed") >= n // 2, seen  # most signals landed inside the work
