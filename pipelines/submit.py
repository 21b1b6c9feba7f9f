"""``bopbench submit``: one config × ensemble of a bench over several datasets as a BOP19 submission.

For each dataset the bench's results CSV (``OUT/<dataset>/<config>/<ensemble>/``, as
:mod:`bopbench.pipelines.run` writes it) is checked with
:func:`~bopbench.datasets.submission.check_submission_csv` — every file is checked before anything
is written — then copied under the form's name ``<METHOD>_<dataset>-test.csv`` into one archive
``DEST/<METHOD>_bop19-submission.zip`` (written to a temporary name, then renamed), with a summary
``DEST/submission.json`` of what it holds.
"""
from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from pathlib import Path

from bopbench.core.errors import DataError
from bopbench.datasets.submission import ARCHIVE_SUFFIX, SUMMARY_FILE, check_submission_csv, submission_filename


@dataclasses.dataclass(frozen=True)
class Submission:
    """The archive, its summary file and every dataset's checked CSV."""

    method: str
    archive: Path
    summary: Path
    files: tuple  # SubmissionFile per dataset, in the order given


def bench_csv(out_dir: Path, ds, config: str, ensemble: tuple[str, ...]) -> Path:
    """The results CSV a bench wrote for ``ds`` × ``config`` × ``ensemble`` (6D localization)."""
    from bopbench.datasets.results import results_filename
    from bopbench.pipelines.run import ensemble_label, results_method

    label = ensemble_label(ensemble)
    return (Path(out_dir) / ds.name / config / label
            / results_filename(results_method(config, ensemble), ds.name, ds.split_type))


def check_files(bop_root: Path, datasets: list[str], out_dir: Path, config: str, ensemble: tuple[str, ...]) -> list:
    """Every dataset's CSV checked (DataError at the first bad one, naming it); ``[(ds, csv, SubmissionFile)]``."""
    from bopbench.datasets.bop import BopDataset

    checked = []
    for name in datasets:
        ds = BopDataset.open(Path(bop_root), name)
        src = bench_csv(out_dir, ds, config, ensemble)
        if not src.is_file():
            raise DataError(f"{src}: not found: bench {name} with config {config} and ensemble "
                            f"{'+'.join(ensemble)} first (bopbench bench --datasets ..., same --out)")
        checked.append((ds, src, check_submission_csv(src, ds)))
    return checked


def make_submission(bop_root: Path, datasets: list[str], out_dir: Path, config: str, ensemble: tuple[str, ...],
                    dest: Path, method: str | None = None) -> Submission:
    """Check, rename and archive the CSVs of ``config`` × ``ensemble`` over ``datasets`` (module doc)."""
    from bopbench.datasets.results import check_name_part
    from bopbench.pipelines.run import results_method

    method = check_name_part(method or results_method(config, ensemble), "method name")
    checked = check_files(bop_root, datasets, out_dir, config, ensemble)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    archive = dest / f"{method}{ARCHIVE_SUFFIX}"
    tmp = archive.with_name(archive.name + ".tmp")
    files = []
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for ds, src, checked_file in checked:
            name = submission_filename(method, ds)
            zf.write(src, arcname=name)
            files.append(dataclasses.replace(checked_file, name=name))
    os.replace(tmp, archive)
    summary = dest / SUMMARY_FILE
    summary.write_text(json.dumps(summary_json(method, archive, files, config, ensemble), indent=2))
    return Submission(method, archive, summary, tuple(files))


def summary_json(method: str, archive: Path, files: list, config: str, ensemble: tuple[str, ...]) -> dict:
    return {"method": method, "archive": archive.name, "config": config, "ensemble": "+".join(ensemble),
            "task": "BOP19 6D localization",
            "files": [{"dataset": f.dataset, "file": f.name, "source": str(f.path), "rows": f.rows,
                       "images": f.images, "target_images": f.target_images, "extra_images": f.extra_images,
                       "times_known": f.times_known, "mean_time": f.mean_time} for f in files]}


def format_submission(sub: Submission) -> str:
    """What ``bopbench submit`` prints: the archive and one line per file."""
    lines = [f"submission {sub.method}: {sub.archive}  (summary {sub.summary})"]
    for f in sub.files:
        t = f"{f.mean_time:.3f} s/image" if f.mean_time >= 0 else "time unknown"
        lines.append(f"  {f.name}: {f.rows} estimates on {f.images} images, every one of the {f.target_images} "
                     f"target images present, {t}" + (f", {f.extra_images} images beyond the targets"
                                                      if f.extra_images else ""))
    return "\n".join(lines)
