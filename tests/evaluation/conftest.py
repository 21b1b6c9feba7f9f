"""Fixtures of the evaluation tests: the tiny synthetic BOP dataset, generated once per session."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_root(tiny_synth_root) -> Path:
    """BOP_ROOT holding ``synth/`` (tiny preset, seed 0; the session-wide copy, read-only)."""
    return tiny_synth_root


@pytest.fixture(scope="session")
def tiny_ds(tiny_root):
    from bopbench.datasets.bop import BopDataset

    return BopDataset.open(tiny_root, "synth")
