"""The run record: the names a tracked run is written and read back with, declared once.

The writer (``bopbench.pipelines.tracking``, ``pipelines.external``, the run's output files) and the
readers (``bopbench.reports``, ``bopbench compare``) import these; every layer may (reports/ must not
import pipelines/). The seconds metrics of the stages are named by their declarations
(:attr:`bopbench.core.stage_names.StageName.metric`).

Tags: a parent run per invocation (``ROLE_TAG = ROLE_PARENT``), a child run per dataset x ensemble x
config (``ROLE_TAG = ROLE_CHILD``, ``PARENT_TAG``, and the :data:`CHILD_TAGS`); ``END_REASON_TAG`` says
why a run ended FAILED or KILLED; ``EXTERNAL_TAG = "true"`` marks runs tracked from another method's
results file.

Files: an ensemble's output folder holds the results CSV, :data:`EVALUATION_FILE`, :data:`MATCHES_FILE`,
:data:`CONFIG_FILE` and :data:`FAILURES_FILE`; the child run logs them under the artifact folders of
:func:`child_artifacts`.
"""
from __future__ import annotations

from pathlib import Path

# -- tags --------------------------------------------------------------------------------------------
ROLE_TAG = "bopbench.role"
ROLE_PARENT = "parent"
ROLE_CHILD = "child"
PARENT_TAG = "mlflow.parentRunId"
END_REASON_TAG = "bopbench.end_reason"
EXTERNAL_TAG = "bopbench.external"
GIT_DIRTY_TAG = "bopbench.git_dirty"
CHILD_TAGS = ("dataset", "ensemble", "config", "task")
"""The tags every child run carries (what a report groups and labels runs by)."""

# -- metric names ---------------------------------------------------------------------------------
RECALL_PREFIX = "recall_obj_"
CI_BOUNDS = ("ci_low", "ci_high")


def ci_names(name: str) -> tuple[str, str]:
    """The metrics of ``name``'s interval: ``(<name>_ci_low, <name>_ci_high)``."""
    return f"{name}_{CI_BOUNDS[0]}", f"{name}_{CI_BOUNDS[1]}"


def recall_metric(obj_id) -> str:
    """The per-object recall metric of ``obj_id``: ``recall_obj_<obj_id>``."""
    return f"{RECALL_PREFIX}{obj_id}"


# -- files and artifacts ------------------------------------------------------------------------------
EVALUATION_FILE = "evaluation.json"
MATCHES_FILE = "matches.npz"  # per-image matching results beside the evaluation: `bopbench compare`
CONFIG_FILE = "config.json"
FAILURES_FILE = "failures.json"
RESULTS_DIR = "results"
EVAL_DIR = "eval"
CONFIG_DIR = "config"
FAILURES_DIR = "failures"
REPORT_DIR = "report"
MATCHES_ARTIFACT = f"{EVAL_DIR}/{MATCHES_FILE}"
"""The per-image matching results a run logs beside its evaluation (paired comparisons)."""
EVALUATION_ARTIFACT = f"{EVAL_DIR}/{EVALUATION_FILE}"
"""A run's evaluation.json as logged (the report reads its per-target loss classes)."""


def evaluation_artifacts(csv_path: Path, out_dir: Path) -> list[tuple[Path, str]]:
    """``[(file, artifact folder)]``: a results CSV and the evaluation files beside it in ``out_dir``."""
    out_dir = Path(out_dir)
    return [(Path(csv_path), RESULTS_DIR), (out_dir / EVALUATION_FILE, EVAL_DIR), (out_dir / MATCHES_FILE, EVAL_DIR)]


def child_artifacts(csv_path: Path, out_dir: Path, with_failures: bool) -> list[tuple[Path, str]]:
    """``[(file, artifact folder)]`` of one ensemble's child run (its config; its failures where any)."""
    out = evaluation_artifacts(csv_path, out_dir) + [(Path(out_dir) / CONFIG_FILE, CONFIG_DIR)]
    if with_failures:
        out.append((Path(out_dir) / FAILURES_FILE, FAILURES_DIR))
    return out
