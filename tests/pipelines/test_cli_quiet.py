"""Quiet by default: `make bench`'s command prints its table and report path, bopbench's own
lines, and no third-party progress bar, log line or Python warning; -v brings them back."""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from pipelines_helpers import FAST

# tqdm's bar ("  45%|████▌     | 5/11 [00:01<00:02, 3.2it/s]"), MLflow's download bars, a Python warning
# ("...: DeprecationWarning: ..."), and a library's log line in MLflow's format ("2026/12/18 13:23:28 INFO mlflow...")
PROGRESS_BAR = re.compile(r"\d+%\|.*\||Downloading artifacts|\d+(\.\d+)?(it|node)/s\]")
PY_WARNING = re.compile(r"\b[A-Z]\w*Warning\b|warnings\.warn")
LIBRARY_LOG = re.compile(r"^\d{4}/\d\d/\d\d \d\d:\d\d:\d\d (DEBUG|INFO|WARNING) (?!bopbench)", re.M)
OUR_ENV = ("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "MLFLOW_LOGGING_LEVEL", "DASK_LOGGING__DISTRIBUTED")  # set by main()
# what distributed logs at INFO when a LocalCluster starts and stops
DASK_CHATTER = ("Scheduler at", "Start Nanny", "Registering Worker", "Starting worker", "Receive client connection",
                "jupyter-server-proxy", "close-stream")


def _bopbench(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k not in OUR_ENV}
    exe = Path(sys.executable).parent / "bopbench"
    return subprocess.run([str(exe), *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=600)


def noise(text: str) -> list[str]:
    """The lines of ``text`` (\\r splits tqdm's redraws) that a normal run must not print."""
    lines = re.split(r"[\r\n]+", text)
    return [ln for ln in lines if PROGRESS_BAR.search(ln) or PY_WARNING.search(ln) or LIBRARY_LOG.match(ln)]


def test_noise_patterns_match_the_libraries_lines():
    """The patterns recognise what tqdm, MLflow and Python print (so the test below can fail)."""
    assert noise("Downloading artifacts: 100%|██████████| 1/1 [00:00<00:00, 16384.00it/s]")
    assert noise("x.py:3: DeprecationWarning: pkg_resources is deprecated")
    assert noise("2026/12/18 13:23:28 INFO mlflow.store.db.utils: Creating initial MLflow database tables...")
    assert not noise("tight+bloated     2   0   0.517   0.540   0.500   0.510  [0.433, 0.600]   2.126")


@pytest.mark.timeout(600)
def test_make_bench_command_is_quiet(tiny_synth_root, tmp_path):
    """`make bench`'s command line on the tiny synthetic dataset (one image, reduced settings), as a
    subprocess whose stdout and stderr are not terminals (a log file, CI)."""
    res = _bopbench("bench", "--dataset", "synth", "--bop-root", str(tmp_path / "bop"), "--synth-root",
                    str(tiny_synth_root), "--synth-preset", "tiny", "--out", "out", "--experiment", "bopbench",
                    "--limit-images", "1", "--ensembles", "tight;tight,noisy", "--set", *FAST, cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "tight+noisy" in res.stdout and "report: " in res.stdout
    assert noise(res.stdout + "\n" + res.stderr) == []
    assert "query_caching: 3 node(s) done after" in res.stderr  # one line per stage instead of a bar

    # on a Dask LocalCluster (warm cache: the bench's nodes): no start-up / shut-down chatter from distributed
    cluster = _bopbench("run", "--dataset", "synth", "--bop-root", str(tiny_synth_root), "--segmentation", "tight",
                        "--config", "freezev2-fast", "--limit-images", "1", "--set", *FAST, "--workers", "1",
                        "--no-track", "--out", "out-cluster", cwd=tmp_path)
    assert cluster.returncode == 0, cluster.stdout + cluster.stderr
    assert "dask dashboard:" in cluster.stderr  # bopbench's own line about the cluster
    chatter = [ln for ln in cluster.stderr.splitlines() if any(w in ln for w in DASK_CHATTER)]
    assert noise(cluster.stdout + "\n" + cluster.stderr) == [] and chatter == []

    loud = _bopbench("-v", "report", "--tracking-uri", f"sqlite:///{tmp_path / 'out' / 'mlflow.db'}",
                     "--out", "report-v", "--overlays", "0", cwd=tmp_path)
    assert loud.returncode == 0, loud.stdout + loud.stderr
    assert any("Downloading artifacts" in ln for ln in noise(loud.stderr))  # -v: the library's bars again


def test_own_warnings_print_one_line_and_library_warnings_only_with_v(monkeypatch, capsys):
    """A warning raised in bopbench's code is one 'warning:' line; one raised in a library is hidden
    unless -v (then logged with its file, line and category)."""
    import logging
    import warnings

    import bopbench.pipelines.console as console

    monkeypatch.setattr(warnings, "showwarning", warnings.showwarning)  # restored after the test
    monkeypatch.setattr(logging.getLogger(), "handlers", list(logging.getLogger().handlers))
    library = str(Path(logging.__file__))  # a file outside bopbench
    for verbosity, shown in ((console.NORMAL, False), (console.VERBOSE, True)):
        console.configure_output(verbosity)
        with warnings.catch_warnings():
            warnings.simplefilter("always")
            warnings.warn_explicit("ours: mend it so", RuntimeWarning, console.__file__, 1)
            warnings.warn_explicit("theirs: deprecated", DeprecationWarning, library, 1)
        err = capsys.readouterr().err
        assert ("warning: ours: mend it so" in err) or ("bopbench: ours: mend it so" in err), err
        assert ("DeprecationWarning: theirs: deprecated" in err) is shown, err
