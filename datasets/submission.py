"""A BOP19 submission: one results CSV per dataset, named and checked as the BOP submission form expects.

The form takes one archive per method holding ``<METHOD>_<DATASET>-<split type>.csv`` per dataset
(``freezev2-tight_lmo-test.csv``; the method name is the same in every file and holds no ``_``,
which the server splits names on). A file passes :func:`check_submission_csv` when it meets the
rules the official toolkit's ``scripts/check_results_bop19.py`` applies
(``inout.check_bop_results``: every line has the 7 fields ``scene_id,im_id,obj_id,score,R,t,time``
with numbers, R 9 and t 3 of them, an optional header on line 1, at least one estimate, and every
row of an image carries the same ``time`` to 1 ms where it is known, i.e. >= 0), and the stricter
ones the toolkit leaves to the evaluation: no NaN / Inf, no object the dataset lacks, no line
repeated, and a row for every target image of ``test_targets_bop19.json``. Each refusal is a
:class:`~bopbench.core.errors.DataError` naming the file and the line (or the missing image).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bopbench.core.errors import DataError
from bopbench.datasets.results import TIME_TOL, parse_results_filename, read_results_table, results_filename

ARCHIVE_SUFFIX = "_bop19-submission.zip"
"""The archive ``<METHOD>_bop19-submission.zip`` (one per method, every dataset's CSV in it)."""
SUMMARY_FILE = "submission.json"


def submission_filename(method: str, ds) -> str:
    """``<method>_<dataset>-<split type>.csv`` of dataset ``ds`` (a BopDataset): the form's file name."""
    return results_filename(method, ds.name, ds.split_type)


@dataclass(frozen=True)
class SubmissionFile:
    """One dataset's CSV that passed the checks.

    Attributes:
        rows: estimates (lines without the header); images: distinct (scene, image) with a row;
        target_images: (scene, image) pairs of the targets file (every one has a row);
        extra_images: images with rows that are no target (the evaluation ignores them);
        times_known: every row has a time >= 0; mean_time: mean seconds per image over the
        images with a known time (-1 if none).
    """

    dataset: str
    path: Path
    name: str
    rows: int
    images: int
    target_images: int
    extra_images: int
    times_known: bool
    mean_time: float


def _fail(path: Path, line: int, msg: str):
    raise DataError(f"{path}: line {line}: {msg}")


def _check_duplicates(path: Path, tab: dict) -> None:
    """No line repeats another one's values (same image, object, score, pose and time)."""
    vals = np.column_stack([tab["scene_id"], tab["im_id"], tab["obj_id"], tab["score"], tab["R"].reshape(-1, 9),
                            tab["t"], tab["time"]])
    first: dict[bytes, int] = {}
    for row, line in zip(vals, tab["line"].tolist()):
        seen = first.setdefault(row.tobytes(), line)
        if seen != line:
            _fail(path, line, f"repeats line {seen} (scene {int(row[0])}, image {int(row[1])}, obj {int(row[2])}); "
                              "each estimate once")


def _check_times(path: Path, tab: dict) -> dict[tuple[int, int], float]:
    """Every row of an image has the same known time (to TIME_TOL s); ``{image: time}``."""
    times: dict[tuple[int, int], tuple[float, int]] = {}
    for sc, im, t, line in zip(tab["scene_id"].tolist(), tab["im_id"].tolist(), tab["time"].tolist(),
                               tab["line"].tolist()):
        if t < 0:  # unknown, as the toolkit reads any negative time
            continue
        prev = times.setdefault((sc, im), (t, line))
        if abs(prev[0] - t) > TIME_TOL:
            _fail(path, line, f"time {t} of scene {sc} image {im} differs from {prev[0]} on line {prev[1]}: every "
                              "row of an image carries the image's run time")
    return {k: v[0] for k, v in times.items()}


def check_submission_csv(path: Path | str, ds, method: str | None = None) -> SubmissionFile:
    """Check one dataset's CSV (``ds``: its BopDataset) by the rules of the module doc.

    ``method``: the name every file of the submission must carry (None: not checked).
    """
    path = Path(path)
    rn = parse_results_filename(path)
    if rn.dataset != ds.name or rn.split != ds.split_type or rn.ext != "csv":
        raise DataError(f"{path}: the file name says dataset {rn.dataset!r}, split {rn.split!r}, extension "
                        f"{rn.ext!r}; the form expects {submission_filename(rn.method, ds)}")
    if method is not None and rn.method != method:
        raise DataError(f"{path}: method {rn.method!r} in the file name, the submission's is {method!r}")
    tab = read_results_table(path, ds.obj_ids)  # every line: fields, numbers, NaN/Inf, R, t, objects
    if len(tab["line"]) == 0:
        raise DataError(f"{path}: no estimate (the toolkit's checker refuses an empty file)")
    _check_duplicates(path, tab)
    times = _check_times(path, tab)
    present = set(zip(tab["scene_id"].tolist(), tab["im_id"].tolist()))
    targets = {(t.scene_id, t.im_id) for t in ds.targets("localization")}
    missing = sorted(targets - present)
    if missing:
        shown = ", ".join(f"scene {s} image {i}" for s, i in missing[:5])
        raise DataError(f"{path}: {len(missing)} of {len(targets)} target images of {ds.targets_file()} have no "
                        f"row: {shown}{' ...' if len(missing) > 5 else ''} (a partial run, --limit-images?)")
    return SubmissionFile(ds.name, path, path.name, len(tab["line"]), len(present), len(targets),
                          len(present - targets), bool((tab["time"] >= 0).all()),
                          float(np.mean(list(times.values()))) if times else -1.0)
