"""Colours per segmentation ensemble and marker shapes per config, shared by every figure."""
from __future__ import annotations

# Okabe-Ito-like qualitative palette (colour-blind safe), then Tableau 10 for more.
COLORS: tuple[str, ...] = (
    "#0072B2", "#E69F00", "#009E73", "#D55E00", "#CC79A7", "#56B4E9", "#F0E442", "#000000",
    "#4E79A7", "#F28E2B", "#59A14F", "#E15759", "#B07AA1", "#76B7B2", "#EDC948", "#9C755F",
)
# (plotly symbol, matplotlib marker) pairs that look alike.
SYMBOLS: tuple[tuple[str, str], ...] = (
    ("circle", "o"), ("square", "s"), ("diamond", "D"), ("triangle-up", "^"), ("x", "X"),
    ("triangle-down", "v"), ("star", "*"), ("pentagon", "p"), ("hexagon", "h"), ("cross", "P"),
)


def ensemble_colors(ensembles: list[str]) -> dict[str, str]:
    """``{ensemble: "#rrggbb"}``: single segmenters first (sorted), then unions (sorted)."""
    ordered = sorted(set(ensembles), key=lambda e: (e.count("+"), e))
    return {e: COLORS[i % len(COLORS)] for i, e in enumerate(ordered)}


def config_symbols(configs: list[str]) -> dict[str, tuple[str, str]]:
    """``{config: (plotly_symbol, matplotlib_marker)}`` in sorted config order."""
    return {c: SYMBOLS[i % len(SYMBOLS)] for i, c in enumerate(sorted(set(configs)))}
