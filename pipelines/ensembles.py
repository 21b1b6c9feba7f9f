"""Limits of the ensemble comparison, light enough for the command line's parser to import
(the parser names them in its help; the driver in :mod:`bopbench.pipelines.run` applies them)."""
from __future__ import annotations

MAX_ENSEMBLE_SEGMENTERS = 5
"""Above this many segmenters a bench runs each alone and their union, not all 2^K - 1 subsets,
unless asked to (``--all-ensembles``): 6 segmenters would be 63 ensembles."""
