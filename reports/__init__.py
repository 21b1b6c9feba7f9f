"""bopbench.reports: dashboards built from tracked MLflow runs (never re-runs anything).

Entry point: :func:`build_report` (``bopbench report``). Modules: ``runs`` (reading MLflow),
``pareto``, ``scatter`` (AR vs FPS), ``tables`` (per-dataset table), ``ensembles``,
``stage_times``, ``recall``, ``overlays`` (qualitative overlays), ``page`` (HTML), ``build``.
"""
from bopbench.reports.build import build_report
from bopbench.reports.runs import ReportError, RunRecord, load_runs

__all__ = ["build_report", "ReportError", "RunRecord", "load_runs"]
