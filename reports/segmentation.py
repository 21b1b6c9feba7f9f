"""The report's segmentation panel: the masks' AP against the poses' AR, and where each ensemble
loses its targets.

Read from the tracked metrics of each child run (:mod:`bopbench.pipelines.mask_scores` logs them):
``segAP`` with ``segAP_ci_low`` / ``_ci_high``, ``AR`` with its interval, and the loss-class shares
``loss_share_<class>`` (:data:`LOSS_CLASSES`; a run without the split of the wrong poses shows
``wrong_pose`` whole) with ``mask_ceiling``. Pose sources, gains of an added segmenter and the overlays
of the classes: :mod:`bopbench.reports.seg_details`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from bopbench.reports.palette import ensemble_colors

LOSS_CLASSES = ("correct", "nms", "selection", "refinement", "coarse", "no_mask")
"""The classes of :mod:`bopbench.evaluation.loss_classes`, in bar order."""
_UNSPLIT = ("correct", "wrong_pose", "no_mask")
_BARS = ("correct", "nms", "selection", "refinement", "coarse", "wrong_pose", "no_mask")
LOSS_COLORS = {"correct": "#009E73", "nms": "#56B4E9", "selection": "#0072B2", "refinement": "#CC79A7",
               "coarse": "#E69F00", "wrong_pose": "#E69F00", "no_mask": "#D55E00"}


def class_label(k: str) -> str:
    """The legend name of a loss class (``nms`` -> ``wrong pose: NMS``)."""
    return {"nms": "wrong pose: NMS", "selection": "wrong pose: selection", "refinement": "wrong pose: refinement",
            "coarse": "wrong pose: coarse"}.get(k, k.replace("_", " "))


@dataclass(frozen=True)
class SegPoint:
    """One run of the panel: its ensemble and config, segAP and AR with intervals, loss shares."""

    label: str
    ensemble: str
    seg_ap: float
    seg_ci: tuple
    ar: float | None
    ar_ci: tuple
    shares: dict
    mask_ceiling: float | None


def segmentation_points(runs) -> list[SegPoint]:
    """The runs that scored their masks (a ``segAP`` metric), in the given order."""
    out = []
    for r in runs:
        m = r.metrics
        if "segAP" not in m:
            continue
        names = LOSS_CLASSES if "loss_share_nms" in m else _UNSPLIT
        shares = {k: m[f"loss_share_{k}"] for k in names if f"loss_share_{k}" in m}
        out.append(SegPoint(f"{r.dataset} · {r.ensemble} · {r.config}", r.ensemble, m["segAP"],
                            (m.get("segAP_ci_low"), m.get("segAP_ci_high")), m.get("AR"),
                            (m.get("AR_ci_low"), m.get("AR_ci_high")), shares, m.get("mask_ceiling")))
    return out


def _err(v, ci) -> tuple[float, float]:
    lo, hi = ci
    return (v - lo if lo is not None else 0.0, hi - v if hi is not None else 0.0)


def segmentation_figure(points: list[SegPoint]):
    """Plotly: left segAP vs AR (one point per run, both intervals), right the stacked loss shares."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    colors = ensemble_colors(sorted({p.ensemble for p in points}))
    fig = make_subplots(rows=1, cols=2, subplot_titles=("mask AP vs pose AR", "where the targets go"))
    for p in (q for q in points if q.ar is not None):
        ex, ey = _err(p.seg_ap, p.seg_ci), _err(p.ar, p.ar_ci)
        fig.add_trace(go.Scatter(x=[p.seg_ap], y=[p.ar], mode="markers", name=p.label,
                                 marker=dict(size=11, color=colors[p.ensemble]),
                                 error_x=dict(type="data", symmetric=False, array=[ex[1]], arrayminus=[ex[0]]),
                                 error_y=dict(type="data", symmetric=False, array=[ey[1]], arrayminus=[ey[0]])),
                      row=1, col=1)
    with_loss = [p for p in points if p.shares]
    for k in (c for c in _BARS if any(c in p.shares for p in with_loss)):
        fig.add_trace(go.Bar(y=[p.label for p in with_loss], x=[p.shares.get(k, 0.0) for p in with_loss],
                             orientation="h", name=class_label(k), marker_color=LOSS_COLORS[k]), row=1, col=2)
    fig.update_layout(barmode="stack", height=max(360, 40 * len(with_loss) + 160), margin=dict(l=40, r=20, t=50, b=40))
    fig.update_xaxes(title_text="segAP (mask AP, BOP22)", row=1, col=1)
    fig.update_yaxes(title_text="AR (BOP19)", row=1, col=1)
    fig.update_xaxes(title_text="share of the targets", range=[0, 1], row=1, col=2)
    return fig


def segmentation_png(points: list[SegPoint], path: Path) -> Path:
    """The same two panels drawn with matplotlib to ``path``; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = ensemble_colors(sorted({p.ensemble for p in points}))
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, max(3.5, 0.45 * len(points) + 1.5)))
    for p in (q for q in points if q.ar is not None):
        ex, ey = _err(p.seg_ap, p.seg_ci), _err(p.ar, p.ar_ci)
        a.errorbar([p.seg_ap], [p.ar], xerr=[[ex[0]], [ex[1]]], yerr=[[ey[0]], [ey[1]]], fmt="o",
                   color=colors[p.ensemble], label=p.label, capsize=3)
    a.set_xlabel("segAP (mask AP, BOP22)")
    a.set_ylabel("AR (BOP19)")
    a.legend(fontsize=7)
    with_loss = [p for p in points if p.shares]
    left = [0.0] * len(with_loss)
    for k in (c for c in _BARS if any(c in p.shares for p in with_loss)):
        vals = [p.shares.get(k, 0.0) for p in with_loss]
        b.barh([p.label for p in with_loss], vals, left=left, color=LOSS_COLORS[k], label=class_label(k))
        left = [x + v for x, v in zip(left, vals)]
    b.set_xlim(0, 1)
    b.set_xlabel("share of the targets")
    b.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))  # beside the bars, not on them
    b.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
