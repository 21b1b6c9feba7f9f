"""Library thread pools pinned to one thread while the pipeline's nodes run.

Every node calls :func:`pin_threads` before its stage (once per process: a worker process, or
the driver under the threaded scheduler, which calls :func:`unpin_threads` after the run).
Benchmarks that time the stages outside the DAG pin the same way, so they time what the
pipeline runs.
"""
from __future__ import annotations

import threading

_pin_lock = threading.Lock()
_pinned: dict[str, object] = {}
_thread = threading.local()  # OpenMP's thread count is a setting of each calling thread


def _pin_openmp_here() -> None:
    """OpenMP regions started from this thread (Open3D's ICP and neighbour searches share torch's
    libgomp) run on one thread: ``omp_set_num_threads`` sets only the calling thread's count, so
    every thread that runs nodes sets its own, or its reductions run in another order (a node of the
    threaded scheduler's second thread moved a score by 1e-11)."""
    if getattr(_thread, "omp", None) is None:
        from threadpoolctl import threadpool_limits

        _thread.omp = threadpool_limits(limits=1, user_api="openmp")


def _load_blas_libraries() -> None:
    """Load every BLAS the stages call before the limits are set: threadpoolctl limits only the
    libraries loaded at that moment, and SciPy brings its own OpenBLAS (numpy's is another one), which
    it loads on the first ``scipy.linalg`` import; loaded later, it would keep its default threads."""
    import scipy.linalg  # noqa: F401
    import torch  # noqa: F401  (its libgomp)


def unpinned_libraries() -> list[str]:
    """The thread-pool libraries of this process that do not run one thread, seen from the calling
    thread (OpenMP's count is the calling thread's), as ``"<file> (<n> threads)"``."""
    from threadpoolctl import threadpool_info

    return [f"{info['filepath']} ({info['num_threads']} threads)" for info in threadpool_info()
            if info["num_threads"] != 1]


def pin_threads() -> None:
    """Run the stages single-threaded inside (torch intra-op, BLAS, OpenMP, Open3D's TBB), once per process.

    Parallelism comes from the scheduler (threads or worker processes running nodes side by
    side), and results do not depend on the scheduler: with one library thread the floating
    point reductions happen in the same order everywhere, so the threaded scheduler, a
    LocalCluster and a remote cluster write bit-identical CSVs.

    The first call of a process should come from its main thread, as the executor does before any
    node thread starts (the threaded scheduler's, an in-process Dask worker's): OpenBLAS (0.3.30 and 0.3.31 measured) ignores
    ``openblas_set_num_threads`` from another thread once the main thread has set the count, so a
    second run in one process would otherwise run BLAS on every core and move scores by 1e-10.
    The limits are checked once set; a library left on more threads raises :class:`RuntimeError`.
    """
    _pin_openmp_here()
    if _pinned.get("done"):  # set last: a node never runs while another is still pinning
        return
    with _pin_lock:
        if _pinned.get("done"):
            return
        import torch
        from threadpoolctl import threadpool_limits

        _load_blas_libraries()
        _pinned["torch"] = torch.get_num_threads()
        torch.set_num_threads(1)
        _pinned["limits"] = threadpool_limits(limits=1)
        left = unpinned_libraries()
        if left:
            _pinned.pop("limits").restore_original_limits()
            torch.set_num_threads(int(_pinned.pop("torch")))
            raise RuntimeError(f"could not limit {', '.join(left)} to one thread from thread "
                               f"{threading.current_thread().name!r}: pin the threads first from the "
                               "main thread (bopbench.pipelines.threads.pin_threads), or run the Dask "
                               "workers as processes")
        try:  # Open3D's TBB reductions (ICP) otherwise depend on how TBB splits the work
            import open3d as o3d

            _pinned["open3d"] = o3d.utility.get_max_threads()
            o3d.utility.set_max_threads(1)
        except (ImportError, AttributeError):
            pass
        _pinned["done"] = True


def unpin_threads() -> None:
    """Undo :func:`pin_threads` in this process (the driver, after a threaded run; the scheduler's
    threads, whose OpenMP counts were pinned, end with it)."""
    omp = getattr(_thread, "omp", None)
    if omp is not None:  # nodes ran in this thread (the in-memory executor)
        omp.restore_original_limits()
        _thread.omp = None
    with _pin_lock:
        if not _pinned.get("done"):
            return
        import torch

        _pinned.pop("done")
        torch.set_num_threads(int(_pinned.pop("torch")))
        _pinned.pop("limits").restore_original_limits()
        if "open3d" in _pinned:
            import open3d as o3d

            o3d.utility.set_max_threads(int(_pinned.pop("open3d")))
        _pinned.clear()
