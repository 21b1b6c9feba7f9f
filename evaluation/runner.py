"""Run :func:`image_errors` over many images: in this process, or in a process pool.

With ``workers > 1`` each worker process opens the dataset, builds the object models and its
own renderer once (pool initializer), and every job's result is collected with
``future.result()``, so a failure in a worker is raised here, naming the image.
"""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import sys
from dataclasses import dataclass
from pathlib import Path

from bopbench.core.errors import BopbenchError

from .image_errors import ImageErrors, ImageJob, image_errors, object_models
from .settings import EvalSettings


@dataclass(frozen=True)
class EvalTask:
    """What a worker needs to rebuild the evaluation context (all picklable)."""

    root: str
    name: str
    split: str
    obj_ids: tuple
    metrics: tuple
    settings: EvalSettings


class _Context:
    """Per-process state: dataset, object models (renderers: :func:`get_vsd_renderer`)."""

    def __init__(self, task: EvalTask, dataset=None):
        if dataset is None:
            from bopbench.datasets.bop import BopDataset

            dataset = BopDataset.open(Path(task.root), task.name, task.split)
        self.task = task
        self.dataset = dataset
        self.models = object_models(dataset, task.obj_ids, task.settings)

    def renderer_for(self, width: int, height: int):
        from .vsd_render import get_vsd_renderer

        return get_vsd_renderer(width, height)

    def run(self, job: ImageJob) -> ImageErrors:
        try:
            return image_errors(job, self.dataset, self.models, self.task.metrics, self.task.settings,
                                self.renderer_for)
        except BopbenchError:
            raise
        except Exception as exc:  # name the image: the traceback of a worker is far away
            raise RuntimeError(f"evaluation of scene {job.scene_id} image {job.im_id} failed: "
                               f"{type(exc).__name__}: {exc}") from exc

    def close(self) -> None:
        """Nothing to release: renderers are per-thread and live as long as the process
        (see :func:`bopbench.evaluation.vsd_render.get_vsd_renderer`)."""


_WORKER: _Context | None = None  # set in pool worker processes only


def _init_worker(task: EvalTask) -> None:
    global _WORKER
    _WORKER = _Context(task)


def _run_chunk(jobs: list[ImageJob]) -> list[ImageErrors]:
    assert _WORKER is not None, "worker not initialised"
    return [_WORKER.run(j) for j in jobs]


def _progress(total: int, enabled: bool, desc: str):
    from tqdm import tqdm

    return tqdm(total=total, disable=not enabled, desc=desc, unit="img", file=sys.stderr, leave=False)


def compute_errors(dataset, jobs: list[ImageJob], task: EvalTask, workers: int = 1,
                   progress: bool = True, desc: str = "evaluating") -> list[ImageErrors]:
    """:class:`ImageErrors` of every job, in job order."""
    out: list[ImageErrors | None] = [None] * len(jobs)
    bar = _progress(len(jobs), progress and len(jobs) > 0, desc)
    try:
        if workers <= 1 or len(jobs) <= 1:
            ctx = _Context(task, dataset)
            try:
                for i, job in enumerate(jobs):
                    out[i] = ctx.run(job)
                    bar.update(1)
            finally:
                ctx.close()
        else:
            # Chunks of a few images amortise pickling; spawn: no EGL state is forked.
            n_chunks = max(workers * 4, 1)
            size = max(1, -(-len(jobs) // n_chunks))
            chunks = [list(range(i, min(i + size, len(jobs)))) for i in range(0, len(jobs), size)]
            with cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                        initializer=_init_worker, initargs=(task,)) as pool:
                futs = {pool.submit(_run_chunk, [jobs[i] for i in idx]): idx for idx in chunks}
                for fut in cf.as_completed(futs):
                    res = fut.result()  # re-raises a worker's exception here
                    for i, r in zip(futs[fut], res):
                        out[i] = r
                    bar.update(len(res))
    finally:
        bar.close()
    return out  # type: ignore[return-value]


def errors_of_jobs(dataset, jobs: list[ImageJob], metrics: tuple, settings: EvalSettings, workers: int = 1,
                   progress: bool = True, desc: str = "evaluating") -> list[ImageErrors | None]:
    """:func:`compute_errors` of the jobs that have estimates; ``None`` for the others, in job order.

    Only the objects some job estimates get their models built (in every worker).
    """
    obj_ids = sorted({int(o) for j in jobs for o in j.est_obj})
    task = EvalTask(str(dataset.root), dataset.name, dataset.split, tuple(obj_ids), tuple(metrics), settings)
    todo = [k for k, j in enumerate(jobs) if len(j.est_obj)]
    done = compute_errors(dataset, [jobs[k] for k in todo], task, workers, progress, desc)
    results: list[ImageErrors | None] = [None] * len(jobs)
    for k, r in zip(todo, done):
        results[k] = r
    return results
