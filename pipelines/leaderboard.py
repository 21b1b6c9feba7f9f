"""Several datasets in one bench: every dataset × ensemble × config in one DAG under one parent run.

``bopbench bench --datasets lmo,tless,...`` (``core``: the seven core BOP datasets) runs one driver of
:func:`~bopbench.pipelines.run.run_benchmark` per dataset × config, each in its own thread, on ONE
executor: a driver's graph is not run alone but handed to :class:`SharedGraphs`, which waits until
every driver still working has handed in its graph of the same phase (ingestion, then query caching,
then the online stages), and runs their union as one Dask graph. Nodes of equal keys (the same
computation) are one node; the scheduler's pool is shared by all datasets, so a small dataset fills
the gaps of a large one. Each driver then writes its CSVs, evaluates and tracks its child runs
(under the one parent) as a bench of one dataset does.

The result is the leaderboard row of every config × ensemble (:mod:`bopbench.reports.leaderboard`):
AR per dataset with its interval, the mean over the datasets with public test GT, the time per image.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

from bopbench.core.errors import BopbenchError, ConfigError
from bopbench.pipelines.scheduling import Executor


@dataclasses.dataclass
class Round:
    """One union graph that ran: how many drivers handed in a graph, its nodes, its wall seconds."""

    drivers: int
    nodes: int
    seconds: float


class SharedGraphs:
    """Runs the graphs of several drivers as one graph per phase on one :class:`Executor`.

    A driver's :meth:`run` blocks until every member still working has handed in a graph (or left);
    then one of the waiting threads runs the union and every member gets the metadata of its own
    keys back (or the exception the union raised). A member that is done (or failed) must
    :meth:`leave`, or the others would wait for it.
    """

    def __init__(self, executor: Executor):
        self._ex = executor
        self._cond = threading.Condition()
        self._active: set[str] = set()
        self._pending: dict[str, dict] = {}
        self._results: dict[str, object] = {}
        self._busy = False
        self.rounds: list[Round] = []

    def member(self, name: str) -> "_Member":
        with self._cond:
            if name in self._active:
                raise ConfigError(f"driver {name!r}: joined twice")
            self._active.add(name)
        return _Member(self, name)

    def leave(self, name: str) -> None:
        with self._cond:
            self._active.discard(name)
            self._pending.pop(name, None)
            self._cond.notify_all()

    def run(self, name: str, graph: dict) -> dict[str, dict]:
        with self._cond:
            self._pending[name] = graph
            self._cond.notify_all()
            while name not in self._results:
                if not self._busy and self._pending and set(self._pending) >= self._active:
                    self._run_round()
                else:
                    self._cond.wait()
            out = self._results.pop(name)
        if isinstance(out, BaseException):
            raise out
        return out

    def _run_round(self) -> None:
        """Run the union of the pending graphs (called holding the lock; released while it runs)."""
        batch, self._pending, self._busy = self._pending, {}, True
        self._cond.release()
        t0 = time.perf_counter()
        try:
            union: dict = {}
            for g in batch.values():
                union.update(g)
            metas = self._ex.run(union)
            res: dict[str, object] = {n: {k: metas[k] for k in g} for n, g in batch.items()}
        except BaseException as exc:  # every member of the round gets it (a stop request included)
            res, union = {n: exc for n in batch}, {}
        finally:
            self._cond.acquire()
        self.rounds.append(Round(len(batch), len(union), time.perf_counter() - t0))
        self._busy = False
        self._results.update(res)
        self._cond.notify_all()


@dataclasses.dataclass
class _Member:
    """What a driver uses as its executor: ``with`` it, ``run`` graphs (see :class:`SharedGraphs`)."""

    shared: SharedGraphs
    name: str

    def __enter__(self) -> "_Member":
        return self

    def __exit__(self, *exc) -> None:
        return None

    def run(self, graph: dict) -> dict[str, dict]:
        return self.shared.run(self.name, graph)


class DatasetTracker:
    """One dataset's view of the bench's :class:`~bopbench.pipelines.tracking.Tracker`: its child runs
    go under the one parent, keyed by dataset (so that two datasets' ``config/ensemble`` never
    collide); the totals of every dataset add up on the parent."""

    def __init__(self, tracker, dataset: str, lock: threading.Lock):
        self._t, self._dataset, self._lock = tracker, dataset, lock

    @property
    def parent_run_id(self):
        return self._t.parent_run_id

    @property
    def error(self):
        return self._t.error

    def progress(self, stage: str, done: int, total: int) -> None:
        self._t.progress(stage, done, total)

    def open_child(self, key: str, *args, **kwargs):
        return self._t.open_child(f"{self._dataset}/{key}", *args, **kwargs)

    def finish_child(self, key: str, *args, **kwargs):
        return self._t.finish_child(f"{self._dataset}/{key}", *args, **kwargs)

    def add_totals(self, metrics: dict[str, float]) -> None:
        with self._lock:
            self._t.add_totals(metrics)


@dataclasses.dataclass
class LeaderboardResult:
    """The outcome of a bench over several datasets: per (dataset, config) its RunResult or its error."""

    runs: dict  # (dataset, config label) → RunResult
    errors: dict  # (dataset, config label) → one line saying why that driver failed
    rounds: list  # the union graphs that ran (Round)
    wall_seconds: float
    datasets: list
    bootstrap: object | None = None  # the jobs' BootstrapSettings (None: no intervals), for the mean's interval


def job_name(opts) -> str:
    return f"{opts.dataset}/{opts.config_label or opts.cfg.name}"


def _drive(member: "_Member", opts, tracker, lock, out: dict, errors: dict, stops: list) -> None:
    """One driver thread: run_benchmark on the shared executor; a failure is kept, never lost."""
    from bopbench.pipelines import interrupts
    from bopbench.pipelines.run import run_benchmark

    key = (opts.dataset, opts.config_label or opts.cfg.name)
    try:
        view = DatasetTracker(tracker, opts.dataset, lock) if tracker is not None else None
        out[key] = run_benchmark(dataclasses.replace(opts, executor=member, track=tracker is not None), view)
    except (KeyboardInterrupt, interrupts.RunInterrupted) as exc:
        stops.append(exc)
    except BopbenchError as exc:
        errors[key] = str(exc)
    except Exception as exc:  # recorded with its type; the other datasets go on
        errors[key] = f"{type(exc).__name__}: {exc}"
    finally:
        member.shared.leave(member.name)


def _resources(jobs: list):
    """The GPU annotation of the jobs' shared graphs (they must agree on ``backends.device``)."""
    from bopbench.pipelines.gpu_resources import gpu_resources

    found = {gpu_resources(o.cfg, o.registry) for o in jobs}
    if len(found) > 1:
        raise ConfigError("bench --datasets: the configs disagree on backends.device (GPU and CPU nodes in one "
                          "DAG); bench them apart, or --set backends.device=... for all")
    return found.pop()


def _warm_code_versions(jobs: list) -> None:
    """Every stage's code version computed once, before the drivers' threads ask for it: it parses the
    stages' source with ``ast``, which CPython 3.11 does not do safely in two threads at once (measured:
    ``SystemError: AST constructor recursion depth mismatch`` failed one of nine drivers)."""
    from bopbench.pipelines.code_version import stage_code_version

    for registry in {id(o.registry): o.registry for o in jobs}.values():
        for spec in registry.stages:
            stage_code_version(spec.name, registry=registry)


def run_leaderboard(jobs: list, tracker=None) -> LeaderboardResult:
    """Run every job (a RunOptions per dataset × config) in one DAG per phase (see the module doc).

    The executor is the first job's (``workers`` / ``scheduler`` / ``threads``); ``tracker``: the
    bench's parent run (its children are the jobs' ensembles), None for no tracking.
    """
    names = [job_name(o) for o in jobs]
    if len(set(names)) != len(names):
        raise ConfigError(f"bench --datasets: a dataset × config is listed twice ({', '.join(names)})")
    first = jobs[0]
    _warm_code_versions(jobs)
    out: dict = {}
    errors: dict = {}
    stops: list = []
    lock = threading.Lock()
    t0 = time.perf_counter()
    with Executor(workers=first.workers, scheduler=first.scheduler, threads=first.threads, progress=first.progress,
                  on_node=tracker.progress if tracker is not None else None, resources=_resources(jobs)) as ex:
        shared = SharedGraphs(ex)
        # every member joins before any driver starts: a round waits for all of them
        members = [shared.member(n) for n in names]
        threads = [threading.Thread(target=_drive, args=(m, o, tracker, lock, out, errors, stops),
                                    name=f"bopbench-driver-{m.name}", daemon=True) for o, m in zip(jobs, members)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    if stops:
        raise stops[0]
    return LeaderboardResult(out, errors, shared.rounds, time.perf_counter() - t0,
                             list(dict.fromkeys(o.dataset for o in jobs)), _bootstrap(jobs[0]))


def _bootstrap(opts):
    from bopbench.evaluation.bootstrap import BootstrapSettings

    return BootstrapSettings(opts.bootstrap, opts.bootstrap_seed, opts.ci_level) if opts.bootstrap else None


def leaderboard_cells(result: LeaderboardResult) -> list:
    """The leaderboard cells of every ensemble of every run (no score where the dataset has no GT)."""
    from bopbench.reports.leaderboard import LeaderboardCell

    cells = []
    for (dataset, config), run in result.runs.items():
        for r in run.results:
            name = "AP" if "AP" in r.metrics else "AR"
            score = r.metrics.get(name) if run.eval_skipped is None else None
            lo, hi = r.metrics.get(f"{name}_ci_low"), r.metrics.get(f"{name}_ci_high")
            t = r.metrics.get("mean_time", -1.0)
            cells.append(LeaderboardCell(dataset, config, r.label, score,
                                         (lo, hi) if lo is not None and hi is not None else None,
                                         t if t > 0 else None, name, r.run_id, run.eval_skipped is None,
                                         _draws(r, name, dataset, result.bootstrap)
                                         if score is not None else None))
    return cells


def _draws(res, score_name: str, dataset: str, settings):
    """The score on each bootstrap resample of one ensemble's images, from its matches file (None without
    one, or without a bootstrap), with the dataset's own seed offset (the datasets resample independently)."""
    from bopbench.core.run_record import MATCHES_FILE
    from bopbench.evaluation.bootstrap import dataset_seed_offset, score_draws
    from bopbench.evaluation.image_matches import load_matches

    path = Path(res.out_dir) / MATCHES_FILE
    if settings is None or not path.exists():
        return None
    return score_draws(load_matches(path), score_name, settings, seed_offset=dataset_seed_offset(dataset))[1]


def leaderboard_table(result: LeaderboardResult):
    """The :class:`~bopbench.reports.leaderboard.Leaderboard` of a bench, datasets in the order given."""
    from bopbench.reports.leaderboard import leaderboard

    return leaderboard(leaderboard_cells(result), result.datasets)
