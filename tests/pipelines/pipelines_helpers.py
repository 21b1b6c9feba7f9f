"""Shared settings of the pipeline tests (a uniquely named module: several test folders
have a conftest.py, so ``from conftest import ...`` would pick the wrong one)."""
from __future__ import annotations

# A reduced FreeZeV2 for fast tests with the real stages (accuracy is not asserted with it).
FAST = ["matching.ransac_iterations=500", "query.n_points=800", "query.icosphere_subdivisions=1",
        "query.min_views=4", "target.n_dense_points=800"]
