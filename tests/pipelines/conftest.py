"""Shared fixtures of the pipeline tests: a hand-made mini BOP dataset and stand-in stages."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from toy_stages import TOY_REGISTRY, make_mini_dataset  # noqa: E402

from bopbench.pipelines.config import build_config  # noqa: E402
from bopbench.pipelines.run import RunOptions  # noqa: E402


@pytest.fixture(scope="session")
def mini_root(tmp_path_factory) -> Path:
    return make_mini_dataset(tmp_path_factory.mktemp("bop"))


@pytest.fixture
def toy_opts(mini_root, tmp_path):
    """RunOptions on the mini dataset with the stand-in stages, a fresh cache, no eval/tracking."""
    def make(**kw):
        base = dict(dataset="mini", bop_root=mini_root, ensembles=[("sa",)], cfg=build_config(),
                    out_dir=tmp_path / "out", cache_dir=tmp_path / "cache", registry=TOY_REGISTRY,
                    evaluate=False, track=False, progress=False)
        base.update(kw)
        return RunOptions(**base)
    return make


@pytest.fixture(scope="session")
def synth_root(tiny_synth_root) -> Path:
    """The tiny synthetic BOP dataset (real data for the real stages; session-wide, read-only)."""
    return tiny_synth_root



@pytest.fixture(scope="session")
def real_ref(synth_root, shared_folder):
    """One cold, tracked run of the real stages on 4 images of the tiny synthetic dataset,
    ensembles ``tight`` and ``tight+bloated``, one thread (so node seconds add up to wall time).

    Made once per session (the workers of ``pytest -n`` share it: the run's result is pickled
    beside its cache). Read-only: tests that change the cache work on a copy of ``cache_dir``
    (:func:`copy_cache`).
    """
    import pickle

    folder = shared_folder("real", lambda d: _real_reference(synth_root, d))
    ref = pickle.loads((folder / "ref.pickle").read_bytes())
    ref.opts = RunOptions(**ref.opts)  # the registry (lambdas: not picklable) is the default one
    return ref


def _real_reference(synth_root: Path, d: Path) -> None:
    import dataclasses
    import pickle
    import time
    from types import SimpleNamespace

    from pipelines_helpers import FAST, LIMIT, poses

    from bopbench.pipelines.run import run_benchmark

    opts = RunOptions(dataset="synth", bop_root=synth_root, ensembles=[("tight",), ("tight", "bloated")],
                      cfg=build_config("freezev2", FAST), out_dir=d / "out", cache_dir=d / "cache",
                      limit_images=LIMIT, metrics=("mssd", "mspd"), tracking_uri=f"sqlite:///{d / 'mlflow.db'}",
                      experiment="t", threads=1, progress=False)
    t0 = time.perf_counter()
    run = run_benchmark(opts)
    wall = time.perf_counter() - t0
    fields = {f.name: getattr(opts, f.name) for f in dataclasses.fields(opts) if f.name != "registry"}
    ref = SimpleNamespace(opts=fields, run=run, wall=wall, dir=d, uri=opts.tracking_uri,
                          poses={r.label: poses(r.csv_path) for r in run.results},
                          csv_text={r.label: r.csv_path.read_text() for r in run.results})
    (d / "ref.pickle").write_bytes(pickle.dumps(ref))
