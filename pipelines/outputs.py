"""The output files of one ensemble of a run, in ``out/<dataset>/<config>/<ensemble>/`` (``<config>-detection``
for the 6D detection task): the BOP results CSV ``<config>-<ensemble>_<dataset>-<split>.csv``, ``config.json``,
``failures.json``, then ``evaluation.json`` and ``matches.npz`` (the file names: :mod:`bopbench.core.run_record`).
"""
from __future__ import annotations

import json
from pathlib import Path

from bopbench.core.run_record import CONFIG_FILE, FAILURES_FILE
from bopbench.pipelines.config import config_to_dict


def ensemble_label(ensemble: tuple[str, ...]) -> str:
    return "+".join(ensemble)


def results_method(config_label: str, ensemble: tuple[str, ...]) -> str:
    """The method part of an ensemble's results file name: ``<config>-<seg1>+<seg2>...``."""
    return f"{config_label}-{ensemble_label(ensemble)}"


def ensemble_dir(out_root: Path, dataset: str, config_label: str, task: str, ensemble: tuple[str, ...]) -> Path:
    """The output folder of one ensemble (localization and detection results of one config do not
    overwrite each other)."""
    config = config_label if task == "localization" else f"{config_label}-detection"
    return Path(out_root) / dataset / config / ensemble_label(ensemble)


def write_ensemble_files(out: Path, ds, config_label: str, ensemble: tuple[str, ...], estimates: list, cfg,
                         failed: dict) -> Path:
    """The results CSV (written first), ``config.json`` and ``failures.json`` of one ensemble; returns the
    CSV's path. ``failed``: ``{(scene_id, im_id): reason}``."""
    from bopbench.datasets.results import results_filename, write_results_csv

    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / results_filename(results_method(config_label, ensemble), ds.name, ds.split_type)
    write_results_csv(csv_path, estimates)
    (out / CONFIG_FILE).write_text(json.dumps(config_to_dict(cfg), indent=2))
    (out / FAILURES_FILE).write_text(json.dumps({f"{s}/{i}": r for (s, i), r in sorted(failed.items())}, indent=2))
    return csv_path


def write_evaluation(out: Path, evaluation, timing: dict, metrics: dict) -> dict:
    """``evaluation.json`` (the scores and the run's timing: FPS, mean seconds per image, the per-stage
    spread) and ``matches.npz`` of one ensemble; returns the JSON written."""
    timed = evaluation.with_fields(timing={"fps": metrics["fps"], "mean_time": metrics["mean_time"],
                                           "per_image_seconds": timing})
    return timed.write(out)
