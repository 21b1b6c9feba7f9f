"""``bopbench track``: other methods' results files as tracked runs beside FreeZeV2's.

Any BOP results CSV (another BOP submission, e.g. the published CNOS+MegaPose files, or a
user's own method) is evaluated exactly as ``bopbench eval`` does, with the bootstrap intervals
of ``bench``, and logged as a child run of one parent per invocation, in the same experiment
as the benches: tags ``dataset``, ``config`` = the method (``--name``, else the method part of
``<method>_<dataset>-<split>.csv``), ``ensemble`` = ``--segmentation`` (else ``external``),
``task`` and ``bopbench.external=true``. Its ``mean_time`` / ``fps`` come from the CSV's
``time`` column; it has no ``sec_per_image_<stage>`` breakdown (the report says so). Artifacts:
the CSV (``results/``), ``eval/evaluation.json`` and ``eval/matches.npz`` (so ``bopbench
compare`` and the report's paired comparisons work against it on the same images).

Every file is read and checked before anything is tracked: a bad file is an error naming it.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from bopbench.core.errors import ConfigError
from bopbench.pipelines.tracking import EXTERNAL_TAG, Tracker, store_location

EXTERNAL_ENSEMBLE = "external"


@dataclasses.dataclass
class ExternalResult:
    """One tracked results file."""

    path: Path
    method: str
    dataset: str
    out_dir: Path
    metrics: dict[str, float]
    evaluation: dict
    run_id: str | None = None


@dataclasses.dataclass(frozen=True)
class TrackOptions:
    """What ``bopbench track`` needs (see ``bopbench track --help``)."""

    results: tuple[Path, ...]
    dataset_root: Path
    dataset: str | None = None
    split: str | None = None
    name: str | None = None
    segmentation: str | None = None
    task: str = "localization"
    metrics: tuple[str, ...] | None = None
    out_dir: Path = Path("out")
    tracking_uri: str | None = None
    experiment: str = "bopbench"
    bootstrap: int = 1000
    bootstrap_seed: int = 0
    ci_level: float = 0.95
    run_name: str | None = None


def _inputs(opts: TrackOptions) -> list[tuple[Path, str, object, object]]:
    """``[(file, method, dataset, estimate table)]``, every file checked before any is scored."""
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import (check_name_part, dataset_split, parse_results_filename,
                                           read_results_table, results_files)
    from bopbench.evaluation.estimates import estimate_table

    if opts.name is not None:
        check_name_part(opts.name, "--name")
    datasets: dict[tuple, object] = {}
    out = []
    for f in results_files(list(opts.results)):
        rn = None
        if opts.dataset is None or opts.name is None:
            rn = parse_results_filename(f)  # DataError naming the file when it cannot be parsed
        key = (opts.dataset, opts.split) if opts.dataset else (rn.dataset, opts.split or dataset_split(rn))
        if key not in datasets:
            datasets[key] = BopDataset.open(opts.dataset_root, *key)
        ds = datasets[key]
        table = estimate_table(read_results_table(f, obj_ids=ds.obj_ids), source=str(f))
        out.append((Path(f), opts.name or rn.method, ds, table))
    seen: dict[tuple[str, str], Path] = {}
    for f, method, ds, _ in out:
        prev = seen.setdefault((method, ds.name), f)
        if prev != f:
            raise ConfigError(f"{prev} and {f}: both would be tracked as method {method!r} on {ds.name}; "
                              f"track them in two calls with different --name")
    return out


def track_results(opts: TrackOptions) -> tuple[list[ExternalResult], Tracker]:
    """Evaluate and track every results file of ``opts``; the results and the tracker (its
    ``parent_run_id``, ``error``). The evaluation files are written under
    ``OUT/external/<dataset>/<method>/`` first, so a tracking failure loses nothing."""
    from bopbench.core.run_record import evaluation_artifacts
    from bopbench.evaluation.bootstrap import BootstrapSettings
    from bopbench.evaluation.scoring import score_estimates, score_metrics

    boot = BootstrapSettings(opts.bootstrap, opts.bootstrap_seed, opts.ci_level) if opts.bootstrap else None
    inputs = _inputs(opts)
    uri, artifact_dir = store_location(opts)
    names = sorted({m for _, m, _, _ in inputs})
    tracker = Tracker(uri, opts.experiment, artifact_dir, opts.run_name or f"track-{'+'.join(names)}",
                      {"dataset": ",".join(sorted({ds.name for _, _, ds, _ in inputs})), "config": ",".join(names),
                       "task": opts.task, EXTERNAL_TAG: "true"})
    results = []
    with tracker:
        for f, method, ds, table in inputs:
            key = str(f)
            tags = {"dataset": ds.name, "ensemble": opts.segmentation or EXTERNAL_ENSEMBLE, "config": method,
                    "task": opts.task, EXTERNAL_TAG: "true"}
            params = {"results_file": str(f.resolve()), "method": method, "dataset": ds.name,
                      "dataset_root": str(Path(opts.dataset_root).resolve()), "split": ds.split, "task": opts.task,
                      "metrics_evaluated": ",".join(opts.metrics) if opts.metrics else "default"}
            tracker.open_child(key, f"{ds.name}-{method}", tags, params)
            scored = score_estimates(ds, table, metrics=opts.metrics, task=opts.task, bootstrap=boot)
            out = Path(opts.out_dir) / "external" / ds.name / method
            ev = scored.with_fields(results_file=str(f)).write(out)
            metrics = score_metrics(ev)
            mean_time = float(ev.get("mean_time", -1.0))
            metrics.update({"mean_time": mean_time, "fps": 1.0 / mean_time if mean_time > 0 else 0.0,
                            "n_images": float(len(set(zip(table.scene_id.tolist(), table.im_id.tolist())))),
                            "n_estimates": float(len(table.scene_id))})
            run_id = tracker.finish_child(key, metrics, evaluation_artifacts(f, out))
            results.append(ExternalResult(f, method, ds.name, out, metrics, ev, run_id))
    return results, tracker

