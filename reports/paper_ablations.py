"""The paper's ablation numbers (Tables 4 and 5), shipped so a report can put ours beside them.

Source: A. Caraffa, D. Boscaini, F. Poiesi, "Accurate and efficient zero-shot 6D pose estimation
with frozen foundation models" (FreeZeV2), Fondazione Bruno Kessler, Trento, 2025 —
Table 4 ("Ablation on pose scoring and matching configuration in 6D localization", label
``tab:topk_results``) and Table 5 ("Ablation on the number M of target candidate masks",
label ``tab:num_masks``). BOP19 AR in percent on LM-O, T-LESS, TUD-L, IC-BIN and YCB-V with CNOS
masks, their mean, and (Table 5 only) the mean seconds per image.

Each row names the config fields it changes relative to the tables' "ours" row (``fields``, dotted keys
of ``bopbench.pipelines`` configs): the preset ``preset`` of ``pipelines/presets/`` changes exactly
those relative to ``abl-ref`` (``freezev2`` with one hypothesis per mask, as the paper's rows rank poses
across masks, L525 and L878 of the paper's .tex; tests/pipelines/test_ablations.py asserts it). Row 1 of Table 4 scores RANSAC by inlier
ratio and ranks by S_ICP alone (alpha = beta = 0), so its fine score's kind does not enter;
row 2 replaces both feature scores by inlier ratios.
"""
from __future__ import annotations

from dataclasses import dataclass, field

CITATION = ("A. Caraffa, D. Boscaini, F. Poiesi. Accurate and efficient zero-shot 6D pose estimation with frozen "
            "foundation models (FreeZeV2). Tables 4 and 5.")
DATASETS = ("LM-O", "T-LESS", "TUD-L", "IC-BIN", "YCB-V")
REFERENCE_PRESET = "abl-ref"
"""The config every row is compared with (Table 4 row 8 = Table 5 row 2, "ours"): ``freezev2``, one hypothesis
per mask."""


@dataclass(frozen=True)
class PaperRow:
    """One row of the paper's ablation tables.

    Attributes:
        preset: the bopbench preset that reproduces it (``abl-ref`` for the reference row).
        table, row: where it is in the paper (table 4 or 5, row number).
        configuration: the row's label in the paper, in words.
        fields: config fields changed relative to ``abl-ref`` (dotted key → value).
        ar: AR in percent per dataset of :data:`DATASETS`.
        mean_ar: the mean AR (percent) the paper prints.
        seconds: mean seconds per image (Table 5 only), else None.
    """

    preset: str
    table: int
    row: int
    configuration: str
    fields: dict = field(default_factory=dict)
    ar: tuple[float, ...] = ()
    mean_ar: float = 0.0
    seconds: float | None = None


ROWS: tuple[PaperRow, ...] = (
    PaperRow("abl-ref", 4, 8, "k=10, α=1, β=1, γ=1 (ours)", {},
             (73.3, 59.7, 95.2, 60.9, 87.8), 75.4, 1.5),
    PaperRow("abl-ransac-inliers-a0b0g1", 4, 1, "RANSAC by inlier ratio; k=10, α=0, β=0, γ=1",
             {"matching.score": "inliers", "refinement.alpha": 0.0, "refinement.beta": 0.0},
             (70.5, 57.8, 91.5, 55.2, 83.9), 71.9),
    PaperRow("abl-ransac-inliers-a1b1g1", 4, 2, "RANSAC and final score by inlier ratios; k=10, α=1, β=1, γ=1",
             {"matching.score": "inliers", "refinement.score": "inliers"},
             (72.0, 59.0, 94.8, 55.4, 84.7), 73.2),
    PaperRow("abl-score-a1b0g0", 4, 3, "k=10, α=1, β=0, γ=0 (coarse S_feat only)",
             {"refinement.beta": 0.0, "refinement.gamma": 0.0},
             (73.1, 59.6, 94.0, 60.0, 85.6), 74.5),
    PaperRow("abl-score-a0b1g0", 4, 4, "k=10, α=0, β=1, γ=0 (fine S_feat only)",
             {"refinement.alpha": 0.0, "refinement.gamma": 0.0},
             (73.1, 59.7, 94.1, 60.4, 85.9), 74.6),
    PaperRow("abl-score-a1b1g0", 4, 5, "k=10, α=1, β=1, γ=0 (coarse × fine S_feat)",
             {"refinement.gamma": 0.0},
             (73.2, 59.5, 94.3, 60.4, 85.9), 74.7),
    PaperRow("abl-score-a0b0g1", 4, 6, "k=10, α=0, β=0, γ=1 (S_ICP only)",
             {"refinement.alpha": 0.0, "refinement.beta": 0.0},
             (71.2, 58.5, 91.5, 60.3, 86.9), 73.7),
    PaperRow("abl-k1", 4, 7, "k=1, α=1, β=1, γ=1 (top-1 matching)",
             {"matching.k": 1},
             (72.8, 59.5, 94.6, 59.4, 87.8), 74.7),
    PaperRow("abl-m-n", 5, 1, "M = N masks per target",
             {"ingestion.extra_masks": 0},
             (71.6, 58.9, 92.1, 59.7, 86.4), 73.7, 1.2),
    PaperRow("abl-m-n2", 5, 3, "M = N + 2 masks per target",
             {"ingestion.extra_masks": 2},
             (73.7, 60.1, 95.7, 60.8, 87.8), 75.6, 1.7),
)


def row_of(preset: str) -> PaperRow | None:
    """The paper row a preset reproduces (None for a preset of no row)."""
    return next((r for r in ROWS if r.preset == preset), None)


REFERENCE_ROW = row_of(REFERENCE_PRESET)
