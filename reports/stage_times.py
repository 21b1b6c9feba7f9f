"""Stage-time breakdown: stacked seconds per image per online stage, per run.

The online stages are :data:`bopbench.reports.runs.STAGES` (``sec_per_image_<stage>``
metrics). Query caching runs offline, once per object model, so it is shown apart as
``sec_per_object_query_caching`` (seconds per object).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bopbench.reports.runs import MISSING, QUERY_CACHING_METRIC, STAGES, RunRecord, fmt, unique_labels

STAGE_COLORS = {"ingestion": "#8DA0CB", "target_features": "#66C2A5", "matching": "#FC8D62",
                "refinement": "#E78AC3", "nms": "#A6D854"}


@dataclass(frozen=True)
class StageTimes:
    """``seconds[stage][i]``: s/image of ``stage`` in run ``i`` (None = not logged).

    ``query_caching[i]``: offline s/object of run ``i`` (None = not logged).
    """

    run_ids: tuple[str, ...]
    labels: tuple[str, ...]
    seconds: dict
    query_caching: tuple[float | None, ...]

    def total(self, i: int) -> float | None:
        """Sum of the logged stages of run ``i`` (None when no stage is logged)."""
        v = [self.seconds[s][i] for s in STAGES if self.seconds[s][i] is not None]
        return sum(v) if v else None

    def missing(self, i: int) -> list[str]:
        """Stages not logged for run ``i``."""
        return [s for s in STAGES if self.seconds[s][i] is None]


def stage_times(runs: list[RunRecord]) -> StageTimes:
    """Collect the stage metrics of every run (in the given order)."""
    labels = unique_labels(runs)
    return StageTimes(
        run_ids=tuple(r.run_id for r in runs),
        labels=tuple(labels[r.run_id] for r in runs),
        seconds={s: tuple(r.metrics.get(f"sec_per_image_{s}") for r in runs) for s in STAGES},
        query_caching=tuple(r.metrics.get(QUERY_CACHING_METRIC) for r in runs),
    )


def _axis_labels(data: StageTimes) -> list[str]:
    return [lab + (" *" if data.missing(i) else "") for i, lab in enumerate(data.labels)]


def stage_figure(data: StageTimes):
    """Plotly: horizontal stacked bars per run (left), query caching s/object per run (right).

    Runs with a stage not logged are marked ``*``; the hover says which stage is missing.
    """
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    ylabels = _axis_labels(data)
    fig = make_subplots(rows=1, cols=2, column_widths=[0.72, 0.28], shared_yaxes=True, horizontal_spacing=0.03,
                        subplot_titles=["online: seconds per image, per stage", "offline: query caching, s / object"])
    for s in STAGES:
        vals = data.seconds[s]
        fig.add_trace(go.Bar(y=ylabels, x=[v if v is not None else 0.0 for v in vals], orientation="h", name=s,
                             marker_color=STAGE_COLORS[s],
                             hovertext=[f"{data.labels[i]}<br>{s}: {fmt(v, 4) if v is not None else MISSING + ' (not logged)'} s/image"
                                        for i, v in enumerate(vals)], hoverinfo="text"), row=1, col=1)
    qc = data.query_caching
    fig.add_trace(go.Bar(y=ylabels, x=[v if v is not None else 0.0 for v in qc], orientation="h",
                         name="query caching (offline)", marker_color="#B3B3B3",
                         text=[fmt(v, 2) if v is not None else MISSING for v in qc], textposition="auto",
                         hovertext=[f"{data.labels[i]}<br>query caching: {fmt(v, 3)} s/object" for i, v in enumerate(qc)],
                         hoverinfo="text"), row=1, col=2)
    # legend below the axis titles at a fixed distance in px (container coordinates), whatever the height
    fig.update_layout(template="plotly_white", barmode="stack", height=max(320, 160 + 34 * len(ylabels)),
                      margin=dict(l=20, r=20, t=50, b=90),
                      legend=dict(orientation="h", yref="container", y=0.0, yanchor="bottom", x=0.5,
                                  xanchor="center", traceorder="normal"),
                      yaxis=dict(autorange="reversed", automargin=True))
    fig.update_xaxes(title_text="s / image", row=1, col=1)
    fig.update_xaxes(title_text="s / object", row=1, col=2)
    return fig


def stage_png(data: StageTimes, path: Path) -> Path:
    """The stage breakdown drawn with matplotlib to ``path``; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ylabels = _axis_labels(data)
    n = len(ylabels)
    fig, (ax, axq) = plt.subplots(1, 2, figsize=(13, 1.2 + 0.42 * max(n, 2)), sharey=True,
                                  gridspec_kw=dict(width_ratios=[3, 1]))
    y = np.arange(n)
    left = np.zeros(n)
    for s in STAGES:
        v = np.array([x if x is not None else 0.0 for x in data.seconds[s]])
        ax.barh(y, v, left=left, color=STAGE_COLORS[s], label=s)
        left += v
    ax.set_yticks(y, ylabels, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("s / image")
    ax.set_title("online: seconds per image, per stage")
    ax.legend(fontsize=8, ncol=len(STAGES), loc="upper center", bbox_to_anchor=(0.5, -0.12 - 0.4 / max(n, 2)),
              frameon=False)
    q = [x if x is not None else 0.0 for x in data.query_caching]
    axq.barh(y, q, color="#B3B3B3")
    for yi, v in zip(y, data.query_caching):
        axq.text(v if v is not None else 0.0, yi, f" {fmt(v, 2)}", va="center", fontsize=8)
    axq.set_xlabel("s / object")
    axq.set_title("offline: query caching")
    for a in (ax, axq):
        a.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
