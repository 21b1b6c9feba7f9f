"""Fixtures of the evaluation tests: the tiny synthetic BOP dataset, generated once per session."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> Path:
    """BOP_ROOT holding ``synth/`` (tiny preset, seed 0)."""
    from bopbench.datasets.synth import generate

    root = tmp_path_factory.mktemp("eval_tiny")
    generate(root, seed=0, preset="tiny")
    return root


@pytest.fixture(scope="session")
def tiny_ds(tiny_root):
    from bopbench.datasets.bop import BopDataset

    return BopDataset.open(tiny_root, "synth")
