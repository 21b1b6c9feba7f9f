"""Per-object recall heat map (objects x runs), one panel per dataset, from ``recall_obj_<id>``."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bopbench.reports.runs import MISSING, RunRecord, fmt, unique_labels


@dataclass(frozen=True)
class RecallPanel:
    """``recall[k][i]``: recall in [0, 1] of object ``obj_ids[k]`` in run ``i`` (None = not logged)."""

    dataset: str
    obj_ids: tuple[int, ...]
    run_ids: tuple[str, ...]
    labels: tuple[str, ...]
    recall: tuple[tuple[float | None, ...], ...]


def recall_panels(runs: list[RunRecord]) -> list[RecallPanel]:
    """One panel per dataset with at least one ``recall_obj_<id>`` metric among its runs."""
    labels = unique_labels(runs)
    out = []
    for ds in sorted({r.dataset for r in runs}):
        rs = [r for r in runs if r.dataset == ds]
        rec = [r.recalls() for r in rs]
        obj_ids = sorted({o for d in rec for o in d})
        if not obj_ids:
            continue
        out.append(RecallPanel(ds, tuple(obj_ids), tuple(r.run_id for r in rs), tuple(labels[r.run_id] for r in rs),
                               tuple(tuple(d.get(o) for d in rec) for o in obj_ids)))
    return out


def _column_labels(p: RecallPanel) -> list[str]:
    """Run labels without the dataset (the panel's title names it)."""
    prefix = f"{p.dataset} · "
    return [lab[len(prefix):] if lab.startswith(prefix) else lab for lab in p.labels]


ROW_PX = 34
LABEL_PX = 130


def recall_figure(panels: list[RecallPanel]):
    """Plotly heat maps stacked vertically (one per dataset), shared colour scale 0..1; gaps = not logged."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    rows = [max(2, len(p.obj_ids)) for p in panels] or [1]
    height = 60 + sum(ROW_PX * r + LABEL_PX for r in rows)
    spacing = min(0.5, LABEL_PX / height) if len(rows) > 1 else 0.0
    fig = make_subplots(rows=max(1, len(panels)), cols=1, row_heights=rows, vertical_spacing=spacing,
                        subplot_titles=[f"{p.dataset}: recall per object" for p in panels] or None)
    for k, p in enumerate(panels):
        text = [[fmt(v, 2) if v is not None else MISSING for v in row] for row in p.recall]
        fig.add_trace(go.Heatmap(
            z=[list(row) for row in p.recall], x=_column_labels(p), y=[f"obj {o}" for o in p.obj_ids],
            zmin=0.0, zmax=1.0, colorscale="Viridis", text=text, texttemplate="%{text}", hoverongaps=True,
            hovertemplate="%{y} · %{x}<br>recall: %{text}<extra></extra>", showscale=k == 0,
            colorbar=dict(title="recall")), row=k + 1, col=1)
        fig.update_yaxes(autorange="reversed", row=k + 1, col=1)
    fig.update_layout(template="plotly_white", height=height, margin=dict(l=70, r=20, t=40, b=LABEL_PX - 30),
                      plot_bgcolor="#eeeeee")
    fig.update_xaxes(tickangle=-25)
    return fig


def recall_png(panels: list[RecallPanel], path: Path) -> Path:
    """The heat maps drawn with matplotlib (grey = not logged) to ``path``; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    heights = [max(2, len(p.obj_ids)) for p in panels] or [1]
    width = max(6.0, 1.3 * max((len(p.run_ids) for p in panels), default=1) + 2)
    fig, axes = plt.subplots(max(1, len(panels)), 1, figsize=(width, 1.6 * len(panels) + 0.4 * sum(heights)),
                             squeeze=False, gridspec_kw=dict(height_ratios=heights))
    cmap = plt.get_cmap("viridis").with_extremes(bad="#dddddd")
    for ax, p in zip(axes[:, 0], panels):
        z = np.array([[np.nan if v is None else v for v in row] for row in p.recall], dtype=float)
        im = ax.imshow(np.ma.masked_invalid(z), vmin=0, vmax=1, cmap=cmap, aspect="auto")
        for (k, i), v in np.ndenumerate(z):
            ax.text(i, k, MISSING if np.isnan(v) else f"{v:.2f}", ha="center", va="center", fontsize=7,
                    color="white" if not np.isnan(v) and v < 0.6 else "black")
        ax.set_yticks(range(len(p.obj_ids)), [f"obj {o}" for o in p.obj_ids], fontsize=8)
        ax.set_xticks(range(len(p.labels)), _column_labels(p), rotation=25, ha="right", fontsize=8)
        ax.set_title(f"{p.dataset}: recall per object", fontsize=10)
        fig.colorbar(im, ax=ax, fraction=0.03, pad=0.01, label="recall")
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
