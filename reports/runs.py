"""Tracked runs, read back from MLflow as plain records.

The reports are built from tracked runs only (they never re-run anything). The schema is the
one ``bopbench.pipelines`` writes (docs/CONTRACTS.md, "MLflow schema"): one parent run per
bench (tag ``bopbench.role=parent``) and one child run per dataset x ensemble x config (tag
``bopbench.role=child``, tags ``dataset``, ``ensemble``, ``config``, ``task``), with metrics
``AR``/``AP``, ``recall_obj_<obj_id>``, ``sec_per_image_<stage>``,
``sec_per_object_query_caching``, ``mean_time`` (s per image) and ``fps``.

Only :func:`load_runs` and the artifact downloads talk to MLflow (through an ``MlflowClient`` made by
:func:`reader_client`, never the module-level ``mlflow`` globals); everything downstream works on :class:`RunRecord` lists, so the figures
can be tested without a tracking store.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from bopbench.core.errors import BopbenchError
from bopbench.core.stage_names import per_image_stages, stage_name
from bopbench.core.run_record import (EVAL_DIR, EVALUATION_ARTIFACT, MATCHES_ARTIFACT, PARENT_TAG,  # noqa: F401
                                      RECALL_PREFIX, RESULTS_DIR, ROLE_CHILD, ROLE_TAG)
from bopbench.core.store import sqlite_path, store_lock

STAGES: tuple[str, ...] = tuple(s.name for s in per_image_stages())
"""Stages whose ``sec_per_image_<stage>`` metrics make up the stage-time breakdown (the
``per_image`` stages of :data:`bopbench.core.stage_names.STAGE_NAMES`)."""

QUERY_CACHING_METRIC = stage_name("query_caching").metric  # sec_per_object_query_caching
DETECTION_TASKS = ("detection", "bop24")
"""``task`` tag values whose runs report AP (BOP24 6D detection) instead of AR."""
MISSING = "—"
"""How a missing value is written in tables and hover texts."""

_RUN_ID_RE = re.compile(r"^[0-9a-f]{32}$")
_MAX_RESULTS = 50_000


class ReportError(BopbenchError):
    """The report cannot be built: unknown experiment, bad filter, no matching runs, ..."""


@dataclass(frozen=True)
class RunRecord:
    """One tracked child run (one dataset x segmentation ensemble x config).

    Attributes:
        run_id: MLflow run id (32 hex characters).
        run_name: MLflow run name ("" when none).
        dataset: ``dataset`` tag (BOP dataset name, e.g. ``synth``, ``tless``); "?" if absent.
        ensemble: ``ensemble`` tag, segmenters joined by "+" (e.g. ``tight+bloated``); "?" if absent.
        config: ``config`` tag (preset name); "?" if absent.
        task: ``task`` tag: ``localization`` (BOP19, AR) or ``detection`` (BOP24, AP), as the
            pipelines log it (``bop19`` / ``bop24`` are accepted too); "localization" if absent.
        metrics: latest value of every metric; NaN / inf values are dropped (treated as missing).
        params: the run's params (strings).
        tags: the run's tags (strings).
        start_time: run start, ms since the epoch (0 if unknown).
        parent_run_id: ``mlflow.parentRunId`` tag or None.
    """

    run_id: str
    run_name: str
    dataset: str
    ensemble: str
    config: str
    task: str
    metrics: dict = field(default_factory=dict)
    params: dict = field(default_factory=dict)
    tags: dict = field(default_factory=dict)
    start_time: int = 0
    parent_run_id: str | None = None

    @property
    def members(self) -> tuple[str, ...]:
        """Segmenters of the ensemble, e.g. ``("tight", "bloated")`` for ``tight+bloated``."""
        return tuple(s for s in self.ensemble.split("+") if s)

    @property
    def is_union(self) -> bool:
        """True when the ensemble unites two or more segmenters."""
        return len(self.members) > 1

    @property
    def score_name(self) -> str:
        """``AR`` (BOP19 tasks) or ``AP`` (BOP24 tasks), whichever this run reports."""
        if "AR" in self.metrics:
            return "AR"
        if "AP" in self.metrics:
            return "AP"
        return "AP" if self.task in DETECTION_TASKS else "AR"

    @property
    def score(self) -> float | None:
        """The run's main accuracy (AR or AP, in [0, 1]) or None when not logged."""
        return self.metrics.get(self.score_name)

    @property
    def sec_per_image(self) -> float | None:
        """Mean time per image in seconds (``mean_time``, else ``1 / fps``) or None."""
        t = self.metrics.get("mean_time")
        if t is not None and t > 0:
            return t
        fps = self.metrics.get("fps")
        if fps is not None and fps > 0:
            return 1.0 / fps
        return None

    @property
    def fps(self) -> float | None:
        """Images per second (``fps``, else ``1 / mean_time``) or None."""
        fps = self.metrics.get("fps")
        if fps is not None and fps > 0:
            return fps
        t = self.metrics.get("mean_time")
        if t is not None and t > 0:
            return 1.0 / t
        return None

    @property
    def method(self) -> str:
        """``ensemble · config``: what a row of the per-dataset table stands for."""
        return f"{self.ensemble} · {self.config}"

    @property
    def label(self) -> str:
        """Short human label ``dataset · ensemble · config``."""
        return f"{self.dataset} · {self.ensemble} · {self.config}"

    def interval(self, name: str | None = None) -> tuple[float, float] | None:
        """The bootstrap interval ``(low, high)`` of a score (default: the main one) from the
        ``<name>_ci_low`` / ``<name>_ci_high`` metrics, or None when not logged."""
        name = name or self.score_name
        lo, hi = self.metrics.get(f"{name}_ci_low"), self.metrics.get(f"{name}_ci_high")
        return (lo, hi) if lo is not None and hi is not None else None

    def recalls(self) -> dict[int, float]:
        """Per-object recall ``{obj_id: recall in [0, 1]}`` from the ``recall_obj_<id>`` metrics."""
        out: dict[int, float] = {}
        for key, value in self.metrics.items():
            if key.startswith(RECALL_PREFIX):
                suffix = key[len(RECALL_PREFIX):]
                if suffix.isdigit():
                    out[int(suffix)] = value
        return dict(sorted(out.items()))


def unique_labels(runs: list[RunRecord]) -> dict[str, str]:
    """``{run_id: label}`` where labels that would collide get the short run id appended."""
    counts: dict[str, int] = {}
    for r in runs:
        counts[r.label] = counts.get(r.label, 0) + 1
    return {r.run_id: r.label if counts[r.label] == 1 else f"{r.label} [{r.run_id[:7]}]" for r in runs}


def display_order(runs: list[RunRecord]) -> list[RunRecord]:
    """Runs sorted for display: task, dataset, single segmenters before unions, ensemble, config, time."""
    return sorted(runs, key=lambda r: (r.task, r.dataset, r.ensemble.count("+"), r.ensemble, r.config, r.start_time))


def latest_per_key(runs: list[RunRecord]) -> list[RunRecord]:
    """Keep the newest run for each (task, dataset, ensemble, config); order by first appearance.

    Repeated benches log the same combination again; tables and ensemble comparisons use the
    latest one, while the scatter shows every run.
    """
    best: dict[tuple, RunRecord] = {}
    order: list[tuple] = []
    for r in runs:
        key = (r.task, r.dataset, r.ensemble, r.config)
        if key not in best:
            order.append(key)
            best[key] = r
        elif r.start_time > best[key].start_time:
            best[key] = r
    return [best[k] for k in order]


def fmt(value: float | None, digits: int = 3) -> str:
    """Format a metric for display; None (missing) becomes an em dash."""
    if value is None:
        return MISSING
    return f"{value:.{digits}f}"


def _finite_metrics(metrics: dict) -> dict[str, float]:
    out = {}
    for key, value in metrics.items():
        try:
            v = float(value)
        except (TypeError, ValueError):
            continue
        if math.isfinite(v):
            out[key] = v
    return out


def _filter_string(runs_filter: str | None) -> str:
    base = f"tags.`{ROLE_TAG}` = '{ROLE_CHILD}'"
    if runs_filter is None or not runs_filter.strip():
        return base
    f = runs_filter.strip()
    if _RUN_ID_RE.match(f):  # a parent run id: that bench's children
        return f"{base} and tags.`{PARENT_TAG}` = '{f}'"
    return f"{base} and {f}"


def _check_store_exists(tracking_uri: str) -> None:
    """A ``sqlite:///path`` store must exist: MLflow would silently create an empty one."""
    path = sqlite_path(tracking_uri)
    if path is None or path.exists():
        return
    raise ReportError(f"tracking store {tracking_uri!r}: {path} does not exist; run `make bench` (or "
                      "`bopbench bench`) first, or pass --tracking-uri pointing at the bench's store")


def reader_client(tracking_uri: str):
    """An ``MlflowClient`` on ``tracking_uri``, made under the store's lock (``core.store``): making it opens
    the store (MLflow checks, and for a new file creates, its schema), which must not happen while a run is
    creating the same store."""
    from mlflow.tracking import MlflowClient

    with store_lock(tracking_uri):
        return MlflowClient(tracking_uri=tracking_uri)


def load_runs(tracking_uri: str, experiment: str = "bopbench", runs_filter: str | None = None) -> list[RunRecord]:
    """Read the child runs of ``experiment`` from the tracking store at ``tracking_uri``.

    Args:
        tracking_uri: MLflow tracking URI, e.g. ``sqlite:///out/mlflow.db``.
        experiment: experiment name.
        runs_filter: None (all child runs), a 32-hex parent run id (the children of that bench),
            or an MLflow search filter ANDed with the child-role condition, e.g.
            ``"tags.dataset = 'synth' and metrics.AR > 0.5"``.

    Returns:
        The matching runs, oldest first.

    Raises:
        ReportError: unknown experiment, invalid filter, or no run matches.
    """
    from mlflow.exceptions import MlflowException

    _check_store_exists(tracking_uri)
    try:
        client = reader_client(tracking_uri)
        exp = client.get_experiment_by_name(experiment)
    except MlflowException as exc:
        raise ReportError(f"tracking store {tracking_uri!r}: cannot be read ({exc}); "
                          "pass --tracking-uri pointing at the bench's store, e.g. sqlite:///out/mlflow.db") from exc
    if exp is None:
        try:
            known = sorted(e.name for e in client.search_experiments())
        except MlflowException:
            known = []
        raise ReportError(f"tracking store {tracking_uri!r}: no experiment named {experiment!r} "
                          f"(known: {', '.join(known) or 'none'}); run `bopbench bench` first or pass --experiment")
    filter_string = _filter_string(runs_filter)
    try:
        found = client.search_runs([exp.experiment_id], filter_string=filter_string,
                                   max_results=_MAX_RESULTS, order_by=["attributes.start_time ASC"])
    except MlflowException as exc:
        raise ReportError(f"--runs {runs_filter!r}: not a valid MLflow filter ({exc}); "
                          "example: \"tags.dataset = 'synth' and tags.config = 'fast'\"") from exc
    if not found:
        what = "no child runs" if not runs_filter else f"no child runs match --runs {runs_filter!r}"
        raise ReportError(f"experiment {experiment!r} in {tracking_uri!r}: {what} "
                          f"(child runs carry the tag {ROLE_TAG}=child); nothing to report")
    records = []
    for run in found:
        tags = dict(run.data.tags)
        records.append(RunRecord(
            run_id=run.info.run_id,
            run_name=run.info.run_name or "",
            dataset=tags.get("dataset", "?"),
            ensemble=tags.get("ensemble", "?"),
            config=tags.get("config", "?"),
            task=tags.get("task", "localization"),
            metrics=_finite_metrics(run.data.metrics),
            params=dict(run.data.params),
            tags=tags,
            start_time=int(run.info.start_time or 0),
            parent_run_id=tags.get(PARENT_TAG),
        ))
    return records


def download_results_csv(tracking_uri: str, run_id: str, dst_dir) -> "Path":
    """Download the run's BOP results CSV artifact (``results/<name>.csv``) into ``dst_dir``.

    Returns:
        Local path of the CSV.

    Raises:
        ReportError: the run has no ``results/*.csv`` artifact, or it cannot be downloaded.
    """
    from pathlib import Path

    from mlflow.exceptions import MlflowException

    try:
        client = reader_client(tracking_uri)
        listed = client.list_artifacts(run_id, RESULTS_DIR)
    except (MlflowException, OSError) as exc:
        raise ReportError(f"run {run_id}: cannot list its artifacts 'results/' ({exc})") from exc
    csvs = sorted(a.path for a in listed if not a.is_dir and a.path.endswith(".csv"))
    if not csvs:
        raise ReportError(f"run {run_id}: no results CSV artifact under 'results/' "
                          "(pipelines log it as results/<method>_<dataset>-<split>.csv)")
    dst = Path(dst_dir)
    dst.mkdir(parents=True, exist_ok=True)
    try:
        return Path(client.download_artifacts(run_id, csvs[0], str(dst)))
    except (MlflowException, OSError) as exc:
        raise ReportError(f"run {run_id}: cannot download artifact {csvs[0]!r} ({exc})") from exc




def download_matches(tracking_uri: str, runs: list[RunRecord], dst_dir) -> dict:
    """``{run_id: Bop19Matches | Bop24Matches}`` of the runs that logged ``eval/matches.npz``.

    Runs without it (older runs, external results) are left out: their intervals come from their
    logged ``*_ci_*`` metrics only, and they take part in no paired comparison.
    """
    from pathlib import Path

    from mlflow.exceptions import MlflowException

    from bopbench.core.errors import DataError
    from bopbench.evaluation.image_matches import load_matches

    client = reader_client(tracking_uri)
    out = {}
    for r in runs:
        try:
            names = {a.path for a in client.list_artifacts(r.run_id, EVAL_DIR)}
            if MATCHES_ARTIFACT not in names:
                continue
            dst = Path(dst_dir) / r.run_id
            dst.mkdir(parents=True, exist_ok=True)
            out[r.run_id] = load_matches(Path(client.download_artifacts(r.run_id, MATCHES_ARTIFACT, str(dst))))
        except (MlflowException, OSError, DataError):
            continue  # unreadable artifact: that run simply has no paired comparison
    return out


def download_losses(tracking_uri: str, runs: list[RunRecord], dst_dir) -> dict[str, dict]:
    """``{run_id: "loss_classes" entry}`` of the runs whose ``eval/evaluation.json`` holds per-target classes."""
    import json
    from pathlib import Path

    from mlflow.exceptions import MlflowException

    client, out = reader_client(tracking_uri), {}
    for r in runs:
        try:
            dst = Path(dst_dir) / r.run_id
            dst.mkdir(parents=True, exist_ok=True)
            ev = json.loads(Path(client.download_artifacts(r.run_id, EVALUATION_ARTIFACT, str(dst))).read_text())
        except (MlflowException, OSError, ValueError):
            continue  # no evaluation artifact: no per-target classes for that run
        loss = ev.get("loss_classes") or {}
        if "targets" in loss:
            out[r.run_id] = loss
    return out
