"""``bopbench compare RUN_A RUN_B``: the paired bootstrap of the score difference of two runs.

A run is named by what a user has at hand, tried in this order:

1. a path: an evaluation folder (``out/<dataset>/<config>/<ensemble>/``, holding ``matches.npz``
   beside ``evaluation.json``), its ``matches.npz`` or ``evaluation.json``, or a BOP results CSV
   (evaluated here: ``--dataset-root``, the dataset from the file name or ``--dataset``,
   ``--task``, ``--metrics``); a folder without ``matches.npz`` is evaluated from its CSV;
2. an MLflow child run of the store (``--tracking-uri``, default ``sqlite:///out/mlflow.db``):
   its run id, a unique prefix of it (as printed by the report), or its run name; its
   ``eval/matches.npz`` artifact is read, else its results CSV is evaluated (dataset root from
   the run's params unless ``--dataset-root``).

Both runs must have been evaluated on the same target images (same dataset and task). Runs scored
with different metric sets are compared on the metrics they share (AR / AP over those), and the
table says so.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

from bopbench.core.errors import DataError
from bopbench.core.run_record import EVAL_DIR, MATCHES_ARTIFACT, MATCHES_FILE, RESULTS_DIR, ROLE_CHILD, ROLE_TAG
from bopbench.core.store import sqlite_path
from bopbench.evaluation.bootstrap import BootstrapSettings, PairedDifference, paired_difference
from bopbench.evaluation.image_matches import Bop19Matches, Bop24Matches, load_matches, restrict_metrics



@dataclass(frozen=True)
class CompareSources:
    """Where runs are looked up and how a results CSV is evaluated when no matches file exists."""

    tracking_uri: str
    experiment: str = "bopbench"
    dataset_root: Path | None = None
    dataset: str | None = None
    task: str = "localization"
    metrics: tuple[str, ...] | None = None


@dataclass(frozen=True)
class ResolvedRun:
    """One side of a comparison: a label, where it came from, its matching results."""

    label: str
    source: str
    matches: Bop19Matches | Bop24Matches
    note: str = ""  # set when the comparison restricted the metrics
    seg: dict | None = None  # its masks' segAP (and interval), where the run scored them


SEG_KEYS = ("segAP", "segAP_ci_low", "segAP_ci_high")


def _seg_of_folder(p: Path) -> dict | None:
    """The mask scores in ``p/evaluation.json`` (``bopbench run`` writes them), None without."""
    f = p / "evaluation.json"
    seg = json.loads(f.read_text()).get("segmentation") if f.is_file() else None
    return {k: seg[k] for k in SEG_KEYS if k in seg} if seg else None


def _evaluate_csv(csv: Path, src: CompareSources, dataset_root: Path | None, dataset: str | None) -> Bop19Matches | Bop24Matches:
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import dataset_split, parse_results_filename, read_results_table
    from bopbench.evaluation import evaluate
    from bopbench.evaluation.estimates import estimate_table

    root = dataset_root or src.dataset_root
    if root is None:
        raise DataError(f"{csv}: a results CSV is evaluated before comparing; pass --dataset-root (the folder "
                        "holding the dataset)")
    if dataset or src.dataset:
        name, split = dataset or src.dataset, None
    else:
        rn = parse_results_filename(csv)
        name, split = rn.dataset, dataset_split(rn)
    ds = BopDataset.open(Path(root), name, split)
    est = estimate_table(read_results_table(csv, obj_ids=ds.obj_ids), source=str(csv))
    _, matches = evaluate(ds, est, metrics=src.metrics, task=src.task, progress=False, return_matches=True)
    return matches


def _from_path(p: Path, src: CompareSources) -> ResolvedRun:
    if p.is_file() and p.suffix == ".npz":
        return ResolvedRun(str(p.parent.name or p), str(p), load_matches(p))
    if p.is_file() and p.name == "evaluation.json":
        p = p.parent
    if p.is_file() and p.suffix == ".csv":
        return ResolvedRun(p.stem, str(p), _evaluate_csv(p, src, None, None))
    if p.is_dir():
        if (p / MATCHES_FILE).is_file():
            return ResolvedRun(p.name, str(p / MATCHES_FILE), load_matches(p / MATCHES_FILE), seg=_seg_of_folder(p))
        csvs = sorted(p.glob("*.csv"))
        if len(csvs) == 1:
            return ResolvedRun(p.name, str(csvs[0]), _evaluate_csv(csvs[0], src, None, None))
        raise DataError(f"{p}: no {MATCHES_FILE} and {'no' if not csvs else 'several'} results CSV: give an "
                        f"evaluation folder of `bopbench run`, a matches.npz or one results CSV")
    raise DataError(f"{p}: not a matches.npz, evaluation.json, results CSV or evaluation folder")


def _find_run(spec: str, src: CompareSources):
    from mlflow.exceptions import MlflowException

    from bopbench.reports.runs import reader_client

    store = sqlite_path(src.tracking_uri)
    if store is not None and not store.exists():
        raise DataError(f"{spec!r}: not a file or folder, and the tracking store {src.tracking_uri} does not exist "
                        "(pass --tracking-uri, or give evaluation folders / CSV files)")
    try:
        client = reader_client(src.tracking_uri)
        exp = client.get_experiment_by_name(src.experiment)
    except MlflowException as exc:
        raise DataError(f"tracking store {src.tracking_uri}: cannot be read ({exc})") from exc
    if exp is None:
        raise DataError(f"{spec!r}: not a file or folder, and {src.tracking_uri} has no experiment "
                        f"{src.experiment!r} (pass --experiment)")
    runs = client.search_runs([exp.experiment_id], filter_string=f"tags.`{ROLE_TAG}` = '{ROLE_CHILD}'", max_results=50_000)
    hits = [r for r in runs if r.info.run_id == spec]
    hits = hits or [r for r in runs if r.info.run_id.startswith(spec) or r.info.run_name == spec]
    if len(hits) != 1:
        what = "no child run" if not hits else f"{len(hits)} child runs"
        sample = ", ".join(f"{r.info.run_id[:8]} ({r.info.run_name})" for r in runs[:6])
        raise DataError(f"{spec!r}: not a file or folder, and {what} of experiment {src.experiment!r} in "
                        f"{src.tracking_uri} match it as a run id, id prefix or run name (runs: {sample or 'none'})")
    return client, hits[0]


def _from_mlflow(spec: str, src: CompareSources, tmp: Path) -> ResolvedRun:
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")  # one small file: no bar
    client, run = _find_run(spec, src)
    rid = run.info.run_id
    label = run.info.run_name or rid[:8]
    names = {a.path for a in client.list_artifacts(rid, EVAL_DIR)}
    if MATCHES_ARTIFACT in names:
        local = client.download_artifacts(rid, MATCHES_ARTIFACT, str(tmp))
        seg = {k: run.data.metrics[k] for k in SEG_KEYS if k in run.data.metrics} or None
        return ResolvedRun(label, f"run {rid[:12]}", load_matches(Path(local)), seg=seg)
    csvs = sorted(a.path for a in client.list_artifacts(rid, RESULTS_DIR) if a.path.endswith(".csv"))
    if not csvs:
        raise DataError(f"run {rid}: no {MATCHES_ARTIFACT} and no results CSV artifact to evaluate")
    local = Path(client.download_artifacts(rid, csvs[0], str(tmp)))
    params = run.data.params
    root = src.dataset_root or (Path(params["dataset_root"]) if params.get("dataset_root") else None)
    return ResolvedRun(label, f"run {rid[:12]} (CSV evaluated)", _evaluate_csv(local, src, root, params.get("dataset")))


def resolve_run(spec: str, src: CompareSources, tmp: Path) -> ResolvedRun:
    """One run of ``bopbench compare`` from its path or MLflow name (see the module doc)."""
    p = Path(spec)
    if p.exists():
        return _from_path(p, src)
    return _from_mlflow(spec, src, tmp)


def compare_runs(spec_a: str, spec_b: str, src: CompareSources,
                 settings: BootstrapSettings | None = None) -> tuple[ResolvedRun, ResolvedRun, list[PairedDifference]]:
    """Resolve both runs and bootstrap ``score(A) - score(B)`` on the same resampled images."""
    with tempfile.TemporaryDirectory(prefix="bopbench-compare-") as tmp:
        a = resolve_run(spec_a, src, Path(tmp) / "a")
        b = resolve_run(spec_b, src, Path(tmp) / "b")
    a, b = on_common_metrics(a, b)
    diffs = paired_difference(a.matches, b.matches, settings, names=(f"A ({a.source})", f"B ({b.source})"))
    return a, b, diffs


def on_common_metrics(a: ResolvedRun, b: ResolvedRun) -> tuple[ResolvedRun, ResolvedRun]:
    """Both runs restricted to the metrics both were scored with (unchanged when they are the same);
    no common metric is a DataError."""
    ma, mb = tuple(a.matches.metrics), tuple(b.matches.metrics)
    if ma == mb or a.matches.task != b.matches.task:  # a task mismatch is reported by check_paired
        return a, b
    common = tuple(x for x in ma if x in mb)
    if not common:
        raise DataError(f"A was scored with {','.join(ma)}, B with {','.join(mb)}: no metric in common; "
                        "re-evaluate one of them with the other's --metrics")
    note = (f"A was scored with {','.join(ma)}, B with {','.join(mb)}: compared on {','.join(common)} "
            f"({a.matches.score_name} over those)")
    return (replace(a, matches=restrict_metrics(a.matches, common), note=note),
            replace(b, matches=restrict_metrics(b.matches, common), note=note))


def format_comparison(a: ResolvedRun, b: ResolvedRun, diffs: list[PairedDifference]) -> str:
    """The readable table of ``bopbench compare``."""
    d0 = diffs[0]
    lines = [f"A: {a.label}  ({a.source})", f"B: {b.label}  ({b.source})",
             f"paired bootstrap over {d0.n_images} images ({a.matches.dataset}, {a.matches.task}), "
             f"{d0.n_boot} resamples, seed {d0.seed}; {100 * d0.level:g}% percentile interval of A - B",
             *([a.note] if a.note else []),
             "",
             f"{'score':<11} {'A':>7} {'B':>7} {'A - B':>8}  {'interval':<19} {'sign flips':>10}"]
    for d in diffs:
        mark = "*" if d.excludes_zero else " "
        lines.append(f"{d.score_name:<11} {d.a:7.4f} {d.b:7.4f} {d.diff:+8.4f}  [{d.low:+.4f}, {d.high:+.4f}]{mark} "
                     f"{d.flip_fraction:10.3f}")
    lines.append("* the interval excludes 0. sign flips: fraction of resamples where A - B does not have the "
                 "observed sign.")
    if a.seg and b.seg:  # the masks' BOP22 segmentation AP, each run's own interval (not paired)
        iv = lambda g: f"[{g['segAP_ci_low']:.4f}, {g['segAP_ci_high']:.4f}]" if "segAP_ci_low" in g else ""  # noqa: E731
        lines.append(f"{'segAP':<11} {a.seg['segAP']:7.4f} {b.seg['segAP']:7.4f} {a.seg['segAP'] - b.seg['segAP']:+8.4f}"
                     f"  (masks; intervals per run, not paired: A {iv(a.seg)} B {iv(b.seg)})")
    return "\n".join(lines)


def comparison_json(a: ResolvedRun, b: ResolvedRun, diffs: list[PairedDifference]) -> str:
    return json.dumps({"a": {"label": a.label, "source": a.source}, "b": {"label": b.label, "source": b.source},
                       "dataset": a.matches.dataset, "task": a.matches.task,
                       "metrics": list(a.matches.metrics), "note": a.note,
                       "differences": [d.as_dict() for d in diffs],
                       "segAP": {"a": a.seg, "b": b.seg}}, indent=2)
