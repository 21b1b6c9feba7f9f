"""The one scoring entry point: estimates → BOP scores, their bootstrap intervals and the per-image
matching results, as one frozen :class:`Evaluation`; written as ``evaluation.json`` and ``matches.npz``
(:mod:`bopbench.core.run_record` names them) and turned into tracked metrics (:meth:`Evaluation.metrics`).

``bopbench run`` / ``bench`` (per ensemble), ``bopbench track`` (per results file) and ``bopbench eval``
score through :func:`score_estimates`.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

from bopbench.core.digest import json_safe
from bopbench.core.run_record import EVALUATION_FILE, MATCHES_FILE, ci_names, recall_metric


@dataclasses.dataclass(frozen=True)
class Evaluation:
    """The scores of one set of estimates.

    Attributes:
        scores: the task's scores (:func:`bopbench.evaluation.evaluate`'s keys), with the intervals
            (``<score>_ci_low`` / ``_ci_high``, ``ci``) where drawn and any fields added with :meth:`with_fields`.
        matches: the per-image matching results the intervals are drawn from (``Bop19Matches`` / ``Bop24Matches``).
    """

    scores: dict
    matches: object = dataclasses.field(repr=False)

    def with_fields(self, **fields) -> "Evaluation":
        """The same evaluation with ``fields`` added to its scores (a results file name, timing...)."""
        return dataclasses.replace(self, scores={**self.scores, **fields})

    def as_json(self) -> dict:
        """The scores as written to ``evaluation.json`` (str keys, plain numbers)."""
        return json_safe(self.scores)

    def write(self, out_dir: Path) -> dict:
        """Write ``evaluation.json`` and ``matches.npz`` into ``out_dir``; returns the JSON written."""
        from bopbench.evaluation.image_matches import save_matches

        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        save_matches(out_dir / MATCHES_FILE, self.matches)
        doc = self.as_json()
        (out_dir / EVALUATION_FILE).write_text(json.dumps(doc, indent=2))
        return doc

    def metrics(self) -> dict[str, float]:
        """The tracked metrics of the scores (:func:`score_metrics`)."""
        return score_metrics(self.as_json())


def score_estimates(dataset, estimates, *, metrics=None, task: str = "localization", images=None, targets=None,
                    workers: int = 1, progress: bool = False, bootstrap=None) -> Evaluation:
    """Score ``estimates`` on ``dataset`` (:func:`bopbench.evaluation.evaluate`), with the bootstrap
    intervals of ``bootstrap`` (a :class:`~bopbench.evaluation.bootstrap.BootstrapSettings`; None or
    ``n_boot == 0``: none; ``ci.seconds`` = what drawing them cost)."""
    from bopbench.evaluation import evaluate

    scores, matches = evaluate(dataset, estimates, metrics=metrics, task=task, workers=workers, progress=progress,
                               images=images, targets=targets, return_matches=True)
    if bootstrap is not None and bootstrap.n_boot:
        from bopbench.evaluation.bootstrap import score_intervals

        t0 = time.perf_counter()
        ci = score_intervals(matches, bootstrap)
        ci["ci"]["seconds"] = time.perf_counter() - t0
        scores = {**scores, **ci}
    return Evaluation(scores, matches)


def score_metrics(evaluation: dict) -> dict[str, float]:
    """The tracked metrics of an evaluation (JSON-safe dict): AR/AP family with their intervals
    (``<score>_ci_low`` / ``_ci_high``), ``recall_obj_<id>`` with theirs."""
    from bopbench.evaluation import SCORE_NAMES

    metrics: dict[str, float] = {}
    for k in SCORE_NAMES["localization"] + SCORE_NAMES["detection"]:
        if k in evaluation and evaluation[k] is not None:
            metrics[k] = float(evaluation[k])
        for b in ci_names(k):
            if evaluation.get(b) is not None:
                metrics[b] = float(evaluation[b])
    obj_ci = (evaluation.get("ci") or {}).get("per_object") or {}
    for obj_id, rec in (evaluation.get("per_object") or {}).items():
        if rec is not None:
            metrics[recall_metric(obj_id)] = float(rec)
            lo, hi = obj_ci.get(obj_id, (None, None))
            if lo is not None and math.isfinite(lo):
                low, high = ci_names(recall_metric(obj_id))
                metrics[low], metrics[high] = lo, hi
    return metrics
