"""Executing a node graph on Dask: threaded (default), a LocalCluster, or an existing cluster.

A graph is a plain Dask task dict ``{cache_key: (node_fn, ctx, key, ..., dep_key, ...)}``;
dependency keys among the arguments are replaced by their node's metadata by Dask. Every
key of the graph is requested, so the executor gets every node's small metadata back and
shows one progress display per stage on stderr: a tqdm bar on a terminal, else (a log file, CI)
one line when the stage's last node is done.

The calling thread waits in short steps and checks for a stop request between them and after
every node (:func:`bopbench.pipelines.interrupts.check`): Ctrl-C or ``kill`` stops the run within a
fraction of a second of the next check, and the nodes already running finish their cache writes.
"""
from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import time
from collections import defaultdict

from bopbench.core.errors import ConfigError
from bopbench.pipelines import interrupts
from bopbench.pipelines.cache import stage_of
from bopbench.pipelines.preflight import check_parallelism

log = logging.getLogger(__name__)
# seconds between two checks for a stop request while the scheduler works
POLL_S = 0.2


class _Bars:
    """One progress display per stage: a tqdm bar created lazily where stderr is a terminal, else
    one INFO log line when the stage's last node is done; ``on_node(stage, done, total)`` after
    every node."""

    def __init__(self, totals: dict[str, int], enabled: bool, on_node=None):
        self.totals = totals
        self.enabled = enabled
        self.terminal = enabled and sys.stderr.isatty()
        self.on_node = on_node
        self.done: dict[str, int] = defaultdict(int)
        self.bars: dict = {}
        self.t0 = time.perf_counter()

    def update(self, key: str) -> None:
        interrupts.check()
        stage = stage_of(key)
        self.done[stage] += 1
        total = self.totals.get(stage, 0)
        if self.on_node is not None:
            self.on_node(stage, self.done[stage], total)
        if not self.enabled:
            return
        if not self.terminal:
            if self.done[stage] == total:
                log.info("%16s: %d node(s) done after %.1f s", stage, total, time.perf_counter() - self.t0)
            return
        from tqdm import tqdm

        if stage not in self.bars:
            self.bars[stage] = tqdm(total=self.totals.get(stage, 0), desc=f"{stage:>16}", unit="node",
                                    file=sys.stderr, leave=True, dynamic_ncols=True)
        self.bars[stage].update(1)

    def close(self) -> None:
        for b in self.bars.values():
            b.close()


class Executor:
    """Runs node graphs on one scheduler; use as a context manager.

    Args:
        workers: None → Dask's threaded scheduler (``threads`` threads, default: CPU count);
            N → a ``distributed.LocalCluster`` of N single-threaded worker processes
            (dashboard on 127.0.0.1, random port).
        scheduler: address of an existing Dask scheduler, e.g. ``tcp://10.0.0.5:8786``.
        threads: threads of the threaded scheduler.
        progress: show a progress bar per stage.
        on_node: called as ``on_node(stage, nodes_done, nodes_total)`` after each node of a graph
            (in the calling thread), e.g. to log progress to the tracking store.
        resources: ``resources(key)`` → the Dask worker resources that node asks for
            (:class:`~bopbench.pipelines.gpu_resources.GpuResources`; None: none). Distributed only:
            the LocalCluster's workers then declare ``GPU=1`` each.
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None, threads: int | None = None,
                 progress: bool = True, on_node=None, resources=None):
        check_parallelism(workers, scheduler, threads)
        self.resources = resources
        self.workers = workers
        self.scheduler = scheduler
        self.threads = threads
        self.progress = progress
        self.on_node = on_node
        self._cluster = None
        self._client = None

    @property
    def kind(self) -> str:
        if self.scheduler:
            return f"distributed:{self.scheduler}"
        if self.workers:
            return f"local-cluster:{self.workers}"
        return f"threaded:{self.threads or 'auto'}"

    def __enter__(self) -> "Executor":
        from bopbench.pipelines.threads import pin_threads

        # from this thread, before any node thread: the threaded scheduler's, or an in-process Dask
        # worker's (LocalCluster(processes=False)), which could not pin BLAS itself (see pin_threads)
        pin_threads()
        if self.workers is not None or self.scheduler is not None:
            from distributed import Client, LocalCluster

            if self.scheduler:
                try:
                    self._client = Client(self.scheduler, timeout=30)
                except OSError as exc:  # refused, timed out, or not a Dask scheduler at that address
                    raise ConfigError(f"--scheduler {self.scheduler}: could not connect to a Dask scheduler "
                                      f"({type(exc).__name__}: {exc}); check the address") from None
            else:
                gpu = {"resources": {"GPU": 1}} if self.resources is not None else {}  # one GPU node per worker
                self._cluster = LocalCluster(n_workers=self.workers, threads_per_worker=1, processes=True,
                                             host="127.0.0.1", dashboard_address="127.0.0.1:0", **gpu)
                self._client = Client(self._cluster)
            link = self.dashboard_link
            if link:
                import importlib.util

                hint = "" if importlib.util.find_spec("bokeh") else "; its pages need `pip install bokeh`"
                print(f"dask dashboard: {link}  ({self.kind}{hint})", file=sys.stderr, flush=True)
        return self

    @property
    def dashboard_link(self) -> str | None:
        """The Dask dashboard's address of the LocalCluster or scheduler in use (None: threaded)."""
        try:
            return self._client.dashboard_link if self._client is not None else None
        except Exception:  # a scheduler without the dashboard (bokeh) installed
            return None

    def __exit__(self, *exc) -> None:
        from bopbench.pipelines.threads import unpin_threads

        unpin_threads()  # nodes of the threaded scheduler ran in this process
        with contextlib.suppress(Exception):
            if self._client is not None:
                self._client.close()
        with contextlib.suppress(Exception):
            if self._cluster is not None:
                self._cluster.close()
        self._client = self._cluster = None

    def run(self, graph: dict) -> dict[str, dict]:
        """Compute every node of ``graph``; returns ``{key: metadata}``."""
        keys = list(graph)
        if not keys:
            return {}
        totals: dict[str, int] = defaultdict(int)
        for k in keys:
            totals[stage_of(k)] += 1
        bars = _Bars(dict(totals), self.progress, self.on_node)
        try:
            if self._client is None:
                return self._run_threaded(graph, keys, bars)
            return self._run_distributed(graph, keys, bars)
        finally:
            bars.close()

    def _run_threaded(self, graph: dict, keys: list[str], bars: _Bars) -> dict[str, dict]:
        """Dask's threaded scheduler in a helper thread; this thread reports each finished node and
        checks for a stop request every :data:`POLL_S` seconds. On a stop the scheduler submits no
        more nodes (its next callback raises) and the running ones finish."""
        import queue
        from concurrent.futures import ThreadPoolExecutor

        import dask.threaded
        from dask.callbacks import Callback
        from dask.system import CPU_COUNT

        finished: queue.Queue = queue.Queue()
        box: dict = {}
        stop = threading.Event()
        # our own pool (dask's default size), so that a stop waits for the running nodes' cache writes
        pool = ThreadPoolExecutor(self.threads or CPU_COUNT, thread_name_prefix="bopbench-node")

        def posttask(key, result, dsk, state, worker_id):
            if stop.is_set():
                raise interrupts.RunInterrupted(interrupts.requested() or signal.SIGINT)
            finished.put(key)

        def schedule():
            try:
                with Callback(posttask=posttask):
                    box["results"] = dask.threaded.get(graph, keys, pool=pool)
            except BaseException as exc:  # handed to the calling thread
                box["error"] = exc
            finally:
                finished.put(None)

        worker = threading.Thread(target=schedule, name="bopbench-scheduler", daemon=True)
        worker.start()
        try:
            while True:
                try:
                    key = finished.get(timeout=POLL_S)
                except queue.Empty:
                    interrupts.check()
                    continue
                if key is None:
                    break
                bars.update(key)
        except BaseException:
            stop.set()
            raise
        finally:  # on a stop: no node starts any more, the running ones finish (and write their entries)
            worker.join()
            pool.shutdown(wait=True, cancel_futures=True)
        if "error" in box:
            raise box["error"]
        return dict(zip(keys, box["results"]))

    def _run_distributed(self, graph: dict, keys: list[str], bars: _Bars) -> dict[str, dict]:
        from distributed import wait

        submitted = graph
        if self.resources is not None:  # GPU nodes to the workers that declare the resource
            from bopbench.pipelines.gpu_resources import check_gpu_workers

            check_gpu_workers(self._client, graph, self.resources)
            submitted = annotated(graph, self.resources)
        futures = self._client.get(submitted, keys, sync=False)
        out: dict[str, dict] = {}
        pending = set(futures)
        try:
            while pending:
                try:
                    done, pending = wait(pending, timeout=POLL_S, return_when="FIRST_COMPLETED")
                except TimeoutError:  # nothing finished within POLL_S
                    done = set()
                interrupts.check()
                for fut in done:
                    out[fut.key] = fut.result()
                    bars.update(fut.key)
        except BaseException:
            self._client.cancel(list(pending))
            raise
        finally:
            for f in futures:
                f.release()
        return out


def annotated(graph: dict, resources):
    """``graph`` as a one-layer Dask HighLevelGraph whose nodes carry their ``resources`` annotation
    (:class:`~bopbench.pipelines.gpu_resources.GpuResources`)."""
    from dask.highlevelgraph import HighLevelGraph, MaterializedLayer

    layer = MaterializedLayer(dict(graph), annotations={"resources": resources})
    return HighLevelGraph({"bopbench": layer}, {"bopbench": set()})
