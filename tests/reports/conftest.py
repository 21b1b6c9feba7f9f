"""Fixtures: a temporary MLflow store with synthetic bench runs (parent + child runs)."""
from __future__ import annotations

from pathlib import Path

import pytest

from reports_fixtures import MISSING_AR, MISSING_RECALL, MISSING_STAGE, LoggedRuns, make_store


@pytest.fixture(scope="session")
def logged(tmp_path_factory) -> LoggedRuns:
    root = tmp_path_factory.mktemp("mlflow_store")
    return make_store(root, drop={MISSING_AR: ["AR"], MISSING_STAGE: ["sec_per_image_matching"],
                                  MISSING_RECALL: ["recall_obj_2"]})


@pytest.fixture(scope="session")
def report_dir(logged, tmp_path_factory) -> Path:
    from bopbench.reports import build_report

    out = tmp_path_factory.mktemp("report")
    index = build_report(logged.uri, logged.experiment, out_dir=out, n_overlays=0)
    assert index == out / "index.html"
    return out
