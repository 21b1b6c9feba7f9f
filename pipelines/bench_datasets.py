"""``bopbench bench --datasets a,b,...``: the leaderboard row of every config × ensemble over several datasets.

``--datasets core`` names the seven core BOP datasets (``datasets.layouts.CORE_DATASETS``). With
``--synth-like`` the datasets are the synthetic stand-ins ``bopbench synth --like NAME`` writes
(under ``--synth-root``, generated where absent, ``--synth-preset``), benched with the simulated
segmenters and ``freezev2-fast`` like the default bench; otherwise they are BOP_ROOT/NAME with
the segmenters that have a detections file for every one of them (or ``--segmentation``).

Every dataset × config runs in one DAG per phase (:mod:`bopbench.pipelines.leaderboard`) under
one parent run; then each dataset's table, the leaderboard table (also ``OUT/leaderboard/leaderboard.json``
and ``leaderboard.txt``, logged on the parent under ``leaderboard/``) and the report.
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

from bopbench.core.errors import ConfigError, DataError

LEADERBOARD_FILES = ("leaderboard.json", "leaderboard.txt")


def parse_datasets(text: str) -> list[str]:
    """``"core"`` → the core datasets; ``"lmo,tless"`` → ``["lmo", "tless"]`` (``core`` may be one item)."""
    from bopbench.datasets.layouts import CORE_DATASETS

    names: list[str] = []
    for part in (p.strip() for p in text.split(",")):
        if part:
            names += list(CORE_DATASETS) if part == "core" else [part]
    if not names:
        raise ConfigError(f"--datasets {text!r}: no dataset named; e.g. --datasets lmo,tless or --datasets core")
    return list(dict.fromkeys(names))


def synth_stand_ins(root: Path, names: list[str], preset: str) -> None:
    """Write ``root/<name>`` with ``synth --like`` where it is absent (one rendering per image size)."""
    from bopbench.datasets.layouts import LIKE_NAMES
    from bopbench.datasets.synth import generate_many

    unknown = [n for n in names if n not in LIKE_NAMES]
    if unknown:
        raise ConfigError(f"--synth-like: no synthetic stand-in for {', '.join(unknown)}; known: {', '.join(LIKE_NAMES)}")
    missing = [n for n in names if not (Path(root) / n).is_dir()]
    if missing:
        print(f"generating the synthetic stand-ins ({preset} preset) of {', '.join(missing)} in {root} ...", flush=True)
        generate_many(Path(root), missing, seed=0, preset=preset)


def _common_segmenters(root: Path, names: list[str], models: str | None) -> tuple[str, ...]:
    """The segmenters with a detections file for every dataset (DataError when none is common)."""
    from bopbench.pipelines.cli import _discover_segmenters

    found = {n: _discover_segmenters(root, n, models) for n in names}
    common = tuple(s for s in found[names[0]] if all(s in f for f in found.values()))
    if not common:
        raise DataError("bench --datasets: no segmenter has a detections file for every dataset ("
                        + "; ".join(f"{n}: {', '.join(f)}" for n, f in found.items())
                        + "); give --segmentation a,b and --detections, or bench the datasets apart")
    return common


def bench_jobs(a, root: Path, names: list[str], ens: list[tuple[str, ...]]) -> list:
    """One RunOptions per dataset × config (``--configs`` / ``--suite`` or the one config)."""
    from bopbench.pipelines.cli import _options
    from bopbench.pipelines.run import check_result_names
    from bopbench.pipelines.suites import suite_configs, suite_presets

    presets = suite_presets(a.configs, a.suite)
    base = _options(a, names[0], root, ens)
    cfgs = suite_configs(presets, a.config, a.overrides, a.task) if presets else [base.cfg]
    jobs = [dataclasses.replace(base, dataset=n, cfg=c, config_label=c.name) for c in cfgs for n in names]
    for o in jobs:  # every results file name, before the parent run opens
        check_result_names(o)
    return jobs


def cmd_bench_datasets(a) -> int:
    """``bench --datasets``: the jobs, one DAG per phase, the tables, the report (exit status)."""
    from bopbench.pipelines.cli import BENCH_SYNTH_PRESET, BENCH_SYNTH_SEGMENTERS, _bench_ensembles

    names = parse_datasets(a.datasets)
    if a.synth_like:
        root = Path(a.synth_root)
        synth_stand_ins(root, names, a.synth_preset)
        a.config = a.config or BENCH_SYNTH_PRESET
        default = BENCH_SYNTH_SEGMENTERS
    else:
        root = Path(a.bop_root)
        missing = [n for n in names if not (root / n).is_dir()]
        if missing:
            raise DataError(f"bench --datasets: not found under {root.resolve()}: {', '.join(missing)} (download them "
                            f"from https://bop.felk.cvut.cz/datasets/, give --bop-root, or --synth-like for the "
                            f"synthetic stand-ins)")
        default = None if (a.segmentation or a.ensembles) else _common_segmenters(root, names, a.models)
    jobs = bench_jobs(a, root, names, _bench_ensembles(a, default))
    print(f"bench: {len(names)} datasets ({', '.join(names)}) in {root}, configs "
          f"{', '.join(dict.fromkeys(o.cfg.name for o in jobs))}, ensembles "
          f"{', '.join('+'.join(e) for e in jobs[0].ensembles)}: one DAG", flush=True)
    return _run_and_report(a, root, names, jobs)


def _run_and_report(a, root: Path, names: list[str], jobs: list) -> int:
    """Run the jobs under one parent run (when tracking), print and write the tables, build the report."""
    import contextlib

    from bopbench.pipelines.leaderboard import run_leaderboard

    tracker = None
    if jobs[0].track:
        from bopbench.pipelines.tracking import Tracker

        label = f"suite-{a.suite}" if a.suite else ",".join(dict.fromkeys(o.cfg.name for o in jobs))
        tracker = Tracker.for_run(dataclasses.replace(jobs[0], dataset=",".join(names)), label)
    with tracker if tracker is not None else contextlib.nullcontext():
        result = run_leaderboard(jobs, tracker)
        rc = _print_runs(result, a.allow_failures)
        _write_leaderboard(result, Path(a.out), tracker)
        if tracker is not None and tracker.parent_run_id and not tracker.error and not a.no_report:
            from bopbench.pipelines.cli import _bench_report

            rc = _bench_report(tracker, jobs[0], root) or rc
        if tracker is not None and tracker.error:
            print(f"\ntracking failed (CSVs and evaluation are on disk): {tracker.error}", file=sys.stderr)
            rc = 1
    return rc


def _print_runs(result, allow_failures: bool) -> int:
    """Each dataset's ensemble table and failures, each failed driver's reason; the exit status."""
    from bopbench.pipelines.run import failure_summary, results_table

    rc = 0
    for (dataset, config), run in result.runs.items():
        print(f"\n{dataset} · {config}" + (f"  (evaluation skipped: {run.eval_skipped})" if run.eval_skipped else ""))
        print(results_table(run))
        for r in run.results:
            for e in r.errors:
                print(f"  {dataset} {r.label}: {e}", file=sys.stderr)
            rc = 1 if r.errors else rc
        summary = failure_summary(run)
        if summary:
            print(f"failed images and skipped candidates of {dataset}:\n{summary}", file=sys.stderr)
        if run.n_failed and not allow_failures:
            print(f"{dataset} · {config}: {run.n_failed} image(s) failed (use --allow-failures to accept)",
                  file=sys.stderr)
            rc = 1
    for (dataset, config), why in result.errors.items():
        print(f"bench: {dataset} · {config} failed: {why}", file=sys.stderr)
        rc = 1
    sys.stdout.flush()
    return rc


def _write_leaderboard(result, out: Path, tracker) -> None:
    """Print the leaderboard table; write it as JSON and text under ``out``, log both on the parent."""
    from bopbench.pipelines.leaderboard import leaderboard_table
    from bopbench.reports.leaderboard import format_leaderboard, leaderboard_json

    if not result.runs:
        return
    table = leaderboard_table(result)
    text = format_leaderboard(table)
    print(f"\nleaderboard ({len(result.datasets)} datasets, one DAG, {result.wall_seconds:.1f} s wall):\n{text}",
          flush=True)
    folder = Path(out) / "leaderboard"
    folder.mkdir(parents=True, exist_ok=True)
    data = {**leaderboard_json(table), "wall_seconds": result.wall_seconds,
            "rounds": [dataclasses.asdict(r) for r in result.rounds]}
    (folder / LEADERBOARD_FILES[0]).write_text(json.dumps(data, indent=2))
    (folder / LEADERBOARD_FILES[1]).write_text(text + "\n")
    if tracker is not None:
        tracker.log_parent_artifacts(folder, "leaderboard")
