"""Bad options of ``run`` / ``bench`` and a failing cache write.

Options: a count that is not >= 1, a scheduler nobody answers at, an output folder that cannot
be written are a clear error and exit status 2 before any work: no dataset generated, no
tracking store, no cache entry. A cache write that fails (no space left: a file-size limit in a
subprocess; a read-only folder) fails its node with a message naming the folder, and leaves no
entry behind that a later run would read back.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from pipelines_helpers import poses

from bopbench.core.errors import CacheWriteError, ConfigError
from bopbench.pipelines.cache import Cache
from bopbench.pipelines.cli import main

HERE = Path(__file__).resolve().parent


def _closed_port() -> int:
    """A local TCP port with nothing listening on it (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _nothing_made(tmp_path: Path) -> list[Path]:
    return sorted(p for p in tmp_path.rglob("*") if p.name != "blocker")


BAD_OPTIONS = {
    "workers 0": (["--workers", "0"], "--workers: expected a number of worker processes >= 1, got 0"),
    "threads 0": (["--threads", "0"], "--threads: expected a number of threads >= 1, got 0"),
    "limit 0": (["--limit-images", "0"], "--limit-images: expected a number of images >= 1, got 0"),
    "limit -1": (["--limit-images", "-1"], "--limit-images: expected a number of images >= 1, got -1"),
}


@pytest.mark.parametrize("command", ["run", "bench"])
@pytest.mark.parametrize("case", sorted(BAD_OPTIONS))
def test_bad_counts_exit_2_before_any_work(tmp_path, capsys, command, case):
    extra, message = BAD_OPTIONS[case]
    where = tmp_path / "w"
    args = [command, "--dataset", "synth", "--out", str(where / "out"), "--cache", str(where / "cache"),
            "--segmentation", "tight", *extra]
    args += ["--synth-root", str(where / "synth")] if command == "bench" else ["--bop-root", str(where / "bop")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"bopbench {command}: error: {message}" in err, err
    assert not where.exists()  # no folder, no synthetic dataset generated, no tracking store


@pytest.mark.parametrize("command", ["run", "bench"])
def test_unreachable_scheduler_exits_2_at_once(tmp_path, capsys, command):
    port = _closed_port()
    where = tmp_path / "w"
    args = [command, "--dataset", "synth", "--out", str(where / "out"), "--cache", str(where / "cache"),
            "--segmentation", "tight", "--scheduler", f"tcp://127.0.0.1:{port}"]
    args += ["--synth-root", str(where / "synth")] if command == "bench" else ["--bop-root", str(where / "bop")]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"--scheduler tcp://127.0.0.1:{port}: no Dask scheduler answers at 127.0.0.1:{port}" in err, err
    assert "dask scheduler" in err and not where.exists()


def test_malformed_scheduler_address():
    from bopbench.pipelines.preflight import check_scheduler_reachable

    for bad in ("tcp://host-without-port", "tcp://:8786", "tcp://h:notaport"):
        with pytest.raises(ConfigError, match="expected tcp://HOST:PORT"):
            check_scheduler_reachable(bad)


@pytest.mark.parametrize("flag", ["--out", "--cache"])
def test_unwritable_folder_exits_2_naming_it(tmp_path, capsys, flag):
    """A file where the folder should be (as root, permission bits do not stop a write: a file
    in the way does, for every user)."""
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder")
    folders = {"--out": tmp_path / "out", "--cache": tmp_path / "cache"}
    folders[flag] = blocker / "sub"
    args = ["run", "--dataset", "synth", "--bop-root", str(tmp_path / "bop"), "--segmentation", "tight",
            "--out", str(folders["--out"]), "--cache", str(folders["--cache"])]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert f"{flag} {blocker / 'sub'}: cannot write there" in err and "a file of that name is in the way" in err, err
    assert not (tmp_path / "cache").exists()  # --out is checked first; nothing else is made


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes through permission bits: the file-in-the-way "
                    "case above covers an unwritable folder there")
def test_read_only_out_folder(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        assert main(["run", "--dataset", "synth", "--bop-root", str(tmp_path), "--segmentation", "tight",
                     "--out", str(ro / "out"), "--cache", str(tmp_path / "cache")]) == 2
        assert f"--out {ro / 'out'}: cannot write there" in capsys.readouterr().err
    finally:
        ro.chmod(0o755)


def test_run_options_are_checked_before_tracking(tmp_path):
    """The same checks on RunOptions (the Python entry point): nothing opened, nothing made."""
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.run import RunOptions, run_benchmark

    opts = RunOptions(dataset="synth", bop_root=tmp_path / "bop", ensembles=[("tight",)], cfg=build_config(),
                      out_dir=tmp_path / "out", cache_dir=tmp_path / "cache", threads=0,
                      tracking_uri=f"sqlite:///{tmp_path / 'mlflow.db'}", progress=False)
    with pytest.raises(ConfigError, match="--threads: expected a number of threads >= 1, got 0"):
        run_benchmark(opts)
    assert list(tmp_path.iterdir()) == []


# -- a failing cache write ---------------------------------------------------------------------------

def _no_leftovers(folder: Path) -> None:
    left = sorted(p.name for p in folder.rglob("*") if p.is_file())
    assert left == [], left


FSIZE_PUT = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from bopbench.core.errors import CacheWriteError
    from bopbench.pipelines.cache import Cache
    cache = Cache(sys.argv[1])
    cache.put("query_caching-small", {"a": np.zeros(10)}, {"n": 1})  # fits
    resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    try:
        cache.put("query_caching-big", {"a": np.zeros(100_000)}, {"n": 2})  # 800 kB > 64 kB
    except CacheWriteError as exc:
        print("CacheWriteError:", exc)
        sys.exit(3)
""")


def test_disk_full_while_writing_an_entry(tmp_path):
    """A write past the file-size limit (what a full disk does to a writer: the write fails part
    way) is a CacheWriteError naming the folder; the partial file is removed, the entry absent."""
    root = tmp_path / "cache"
    out = subprocess.run([sys.executable, "-c", FSIZE_PUT, str(root)], capture_output=True, text=True, timeout=120)
    assert out.returncode == 3, out.stderr
    assert f"cannot write to the cache folder {root / 'query_caching'}" in out.stdout, out.stdout
    assert "File too large" in out.stdout
    cache = Cache(root)
    assert cache.has("query_caching-small") and not cache.has("query_caching-big")
    assert sorted(p.name for p in (root / "query_caching").iterdir()) == ["query_caching-small.json",
                                                                         "query_caching-small.npz"]
    assert cache.verify() == {"checked": 1, "bad": {}, "orphans": []}


def test_a_failed_metadata_write_leaves_no_value_behind(tmp_path):
    """The value written, then the metadata (the commit point) cannot be renamed into place (a
    folder is in its way): CacheWriteError naming the folder, and the value is removed again."""
    root = tmp_path / "cache"
    blocker = root / "nms" / "nms-x.json"
    blocker.mkdir(parents=True)
    (blocker / "keep").write_text("")
    with pytest.raises(CacheWriteError, match=f"cannot write to the cache folder {root / 'nms'}: Is a directory"):
        Cache(root).put("nms-x", {"a": np.ones(3)}, {"ok": True})
    assert sorted(p.name for p in (root / "nms").iterdir()) == ["nms-x.json"]  # the blocker only


RUN_FSIZE = textwrap.dedent("""
    import json, resource, sys
    sys.path.insert(0, sys.argv[3])
    from toy_stages import TOY_REGISTRY
    from bopbench.core.errors import BopbenchError
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.run import RunOptions, run_benchmark
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[4]), resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    opts = RunOptions(dataset="mini", bop_root=sys.argv[1], ensembles=[("sa",)], cfg=build_config(),
                      out_dir=sys.argv[2] + "/out", cache_dir=sys.argv[2] + "/cache", registry=TOY_REGISTRY,
                      evaluate=False, track=False, progress=False, threads=1)
    try:
        run_benchmark(opts)
    except BopbenchError as exc:
        print(exc)
        sys.exit(3)
""")


def _summary(run) -> dict:
    return {"failed": sorted(run.results[0].failed), "ran": {s: len(v) for s, v in run.ran.items()},
            "rows": poses(run.results[0].csv_path)}  # without the time column


@pytest.mark.timeout(600)
def test_a_run_whose_cache_cannot_be_written(mini_root, toy_opts, tmp_path):
    """A run (stand-in stages, mini dataset) in a subprocess under a file-size limit that the
    ingestion value exceeds: the ingestion node fails naming its cache folder and the run stops
    with that message; nothing of it is committed, so the run without the limit on that cache
    computes every node and gives the reference's results."""
    from bopbench.pipelines.run import run_benchmark

    ref = _summary(run_benchmark(toy_opts(cache_dir=tmp_path / "ref-cache", out_dir=tmp_path / "ref-out",
                                          threads=1)))
    assert ref["ran"]["ingestion"] == 1
    sizes = sorted(f.stat().st_size for f in (tmp_path / "ref-cache").rglob("*") if f.is_file())
    ingestion = max(f.stat().st_size for f in (tmp_path / "ref-cache" / "ingestion").glob("*.npz"))
    assert ingestion == sizes[-1] and sizes[-2] < ingestion  # the one file past the limit below
    w = tmp_path / "w"
    out = subprocess.run([sys.executable, "-c", RUN_FSIZE, str(mini_root), str(w), str(HERE),
                          str((sizes[-2] + ingestion) // 2)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 3, out.stderr[-3000:]
    folder = w / "cache" / "ingestion"
    assert "segmentation ingestion failed" in out.stdout, out.stdout
    assert f"cannot write to the cache folder {folder}: File too large" in out.stdout, out.stdout
    cache = Cache(w / "cache")
    assert cache.keys() == [] and cache.verify() == {"checked": 0, "bad": {}, "orphans": []}
    assert list(folder.iterdir()) == []
    again = run_benchmark(toy_opts(cache_dir=w / "cache", out_dir=w / "out", threads=1))
    assert _summary(again) == ref
