"""The BOP leaderboard row: one row per config × segmentation ensemble over several datasets.

Each row holds the score (AR for BOP19 6D localization, AP for BOP24 6D detection) on every dataset
with its 95 % bootstrap interval over the images, the plain mean of the scores over the datasets
that have public test GT, and the mean seconds per image over all the row's datasets (the BOP
leaderboard's "time" column). A dataset whose test GT is not public (ITODD and HB as shipped) has no
score here: its column says "submission only" (its score comes from the BOP evaluation server) and
the mean names the datasets it is taken over.

The table is built from :class:`LeaderboardCell` values, whichever side holds them: the bench's
in-memory results (``bopbench.pipelines.leaderboard``) or the tracked runs
(:func:`cells_from_runs`, for the report).
"""
from __future__ import annotations

import html
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bopbench.reports.runs import MISSING, RunRecord, fmt, latest_per_key

SUBMISSION_ONLY = "submission only"
"""What a cell of a dataset without public test GT shows."""


@dataclass(frozen=True)
class LeaderboardCell:
    """One dataset × config × ensemble result.

    Attributes:
        score: AR (or AP) in [0, 1]; None where the dataset has no GT (submission only).
        interval: ``(low, high)`` 95 % bootstrap interval of ``score``, None when not computed.
        sec_per_image: mean seconds per image (segmentation + pose), None when unknown.
        score_name: ``AR`` or ``AP``.
        run_id: the tracked child run, None when the bench did not track.
        draws: ``(B,)`` the score on each bootstrap resample of the dataset's images (None: not kept);
            the rows' mean interval is taken over them.
    """

    dataset: str
    config: str
    ensemble: str
    score: float | None
    interval: tuple[float, float] | None
    sec_per_image: float | None
    score_name: str = "AR"
    run_id: str | None = None
    has_gt: bool | None = None  # whether the dataset has test GT (None: known from the score alone)
    draws: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def without_gt(self) -> bool:
        return self.has_gt is False or (self.has_gt is None and self.score is None)


@dataclass(frozen=True)
class LeaderboardRow:
    """One config × ensemble over the table's datasets (``None``: not run, or no GT)."""

    config: str
    ensemble: str
    scores: tuple[float | None, ...]  # per dataset, in the table's order
    intervals: tuple[tuple[float, float] | None, ...]
    mean: float | None  # plain mean over the table's datasets with GT; None if one of them is missing
    sec_per_image: float | None  # mean over every dataset of the row; None if one is missing
    mean_interval: tuple[float, float] | None = None  # 95 % interval of the mean (see mean_interval)

    @property
    def fps(self) -> float | None:
        return 1.0 / self.sec_per_image if self.sec_per_image else None


@dataclass(frozen=True)
class Leaderboard:
    """The table: ``datasets`` in column order, ``with_gt`` those the mean is taken over."""

    score_name: str
    datasets: tuple[str, ...]
    with_gt: tuple[str, ...]
    rows: tuple[LeaderboardRow, ...]

    @property
    def submission_only(self) -> tuple[str, ...]:
        return tuple(d for d in self.datasets if d not in self.with_gt)

    @property
    def mean_label(self) -> str:
        """``mean AR (lmo, tless)``: the mean's column header, naming its datasets."""
        return f"mean {self.score_name} ({', '.join(self.with_gt) or 'none'})"


def mean_interval(cells: list[LeaderboardCell]) -> tuple[float, float] | None:
    """The 95 % percentile interval of the plain mean of the cells' scores: each dataset's images
    resampled on their own (the datasets are independent; each cell's ``draws`` come from its own seed),
    the mean taken resample by resample. None unless every cell kept as many draws."""
    from bopbench.evaluation.bootstrap import percentile_interval

    draws = [c.draws for c in cells]
    if not draws or any(d is None for d in draws) or len({len(d) for d in draws}) != 1:
        return None
    lo, hi = percentile_interval(np.mean(np.stack(draws), axis=0))
    return (float(lo), float(hi)) if np.isfinite(lo) and np.isfinite(hi) else None


def _row(cells: dict[str, LeaderboardCell], datasets: tuple[str, ...], with_gt: tuple[str, ...],
         config: str, ensemble: str) -> LeaderboardRow:
    scores = tuple(cells[d].score if d in cells else None for d in datasets)
    intervals = tuple(cells[d].interval if d in cells else None for d in datasets)
    gt_scores = [cells[d].score if d in cells else None for d in with_gt]
    mean = float(np.mean(gt_scores)) if gt_scores and all(s is not None for s in gt_scores) else None
    times = [cells[d].sec_per_image if d in cells else None for d in datasets]
    sec = float(np.mean(times)) if times and all(t is not None for t in times) else None
    mean_ci = mean_interval([cells[d] for d in with_gt]) if mean is not None else None
    return LeaderboardRow(config, ensemble, scores, intervals, mean, sec, mean_ci)


def leaderboard(cells: list[LeaderboardCell], datasets: list[str] | None = None) -> Leaderboard:
    """The table of ``cells`` (one per dataset × config × ensemble), rows by mean score, best first.

    ``datasets``: the column order (default: sorted). A dataset is "submission only" when it has cells
    and every one is without GT; the others are "with GT" (one that did not run is missing, a dash),
    and the mean of a row is the plain mean of its scores on those (None when one is missing).
    """
    order = tuple(datasets) if datasets else tuple(sorted({c.dataset for c in cells}))
    no_gt = {d for d in order if any(c.dataset == d for c in cells)
             and all(c.without_gt for c in cells if c.dataset == d)}
    with_gt = tuple(d for d in order if d not in no_gt)
    by_method: dict[tuple[str, str], dict[str, LeaderboardCell]] = {}
    for c in cells:
        by_method.setdefault((c.config, c.ensemble), {})[c.dataset] = c
    rows = [_row(cs, order, with_gt, cfg, ens) for (cfg, ens), cs in by_method.items()]
    rows.sort(key=lambda r: (r.mean is None, -(r.mean or 0.0), r.config, r.ensemble.count("+"), r.ensemble))
    names = {c.score_name for c in cells}
    return Leaderboard(names.pop() if len(names) == 1 else "AR/AP", order, with_gt, tuple(rows))


def cells_from_runs(runs: list[RunRecord], matches: dict | None = None, settings=None) -> list[LeaderboardCell]:
    """The cells of tracked child runs (the latest of each dataset × ensemble × config); ``matches``
    (``{run_id: matching results}``) gives each cell its bootstrap draws, for the mean's interval."""
    return [LeaderboardCell(r.dataset, r.config, r.ensemble, r.score, r.interval(), r.sec_per_image,
                            r.score_name, r.run_id, draws=_run_draws(r, matches, settings))
            for r in latest_per_key(runs)]


def _run_draws(r: RunRecord, matches: dict | None, settings) -> np.ndarray | None:
    from bopbench.core.errors import BopbenchError
    from bopbench.evaluation.bootstrap import BootstrapSettings, dataset_seed_offset, score_draws

    if not matches or r.run_id not in matches or r.score is None:
        return None
    try:
        return score_draws(matches[r.run_id], r.score_name, settings or BootstrapSettings(),
                           dataset_seed_offset(r.dataset))[1]
    except BopbenchError:
        return None


def _score_text(v: float | None, ci: tuple[float, float] | None, has_gt: bool, cis: bool) -> str:
    if not has_gt:
        return SUBMISSION_ONLY
    if v is None:
        return MISSING
    return f"{v:.3f}" + (f" [{ci[0]:.3f}, {ci[1]:.3f}]" if cis and ci is not None else "")


def format_leaderboard(table: Leaderboard) -> str:
    """The table as aligned text (what ``bopbench bench --datasets`` prints)."""
    cis = any(ci is not None for r in table.rows for ci in r.intervals)
    head = ["config · ensemble", *table.datasets, table.mean_label, "s/image", "FPS"]
    body = [[f"{r.config} · {r.ensemble}",
             *(_score_text(v, ci, d in table.with_gt, cis) for d, v, ci in zip(table.datasets, r.scores, r.intervals)),
             _score_text(r.mean, r.mean_interval, True, cis), fmt(r.sec_per_image), fmt(r.fps, 2)]
            for r in table.rows]
    widths = [max(len(x[j]) for x in [head, *body]) for j in range(len(head))]
    lines = ["  ".join(x[j].ljust(widths[j]) if j == 0 else x[j].rjust(widths[j]) for j in range(len(head)))
             for x in [head, *body]]
    lines.insert(1, "-" * len(lines[0]))
    notes = [f"{table.mean_label}: the plain mean over the datasets with public test GT; s/image: the mean over "
             f"all the row's datasets (FPS = 1 / it)"]
    if cis:
        notes.append(f"[low, high]: 95% percentile bootstrap interval of {table.score_name} over the images; of the "
                     "mean: each dataset's images resampled on their own, the mean taken per resample")
    if table.submission_only:
        notes.append(f"{SUBMISSION_ONLY}: {', '.join(table.submission_only)} ship without test GT; their scores "
                     "come from the BOP evaluation server (bopbench submit)")
    return "\n".join(lines + ["(" + n + ")" for n in notes])


def leaderboard_json(table: Leaderboard) -> dict:
    """The table as JSON-safe data (``leaderboard.json``, the report's data)."""
    return {"score_name": table.score_name, "datasets": list(table.datasets), "with_gt": list(table.with_gt),
            "submission_only": list(table.submission_only),
            "rows": [{"config": r.config, "ensemble": r.ensemble, "mean": r.mean,
                      "mean_interval": list(r.mean_interval) if r.mean_interval else None,
                      "sec_per_image": r.sec_per_image,
                      "fps": r.fps, "scores": dict(zip(table.datasets, r.scores)),
                      "intervals": {d: list(ci) if ci else None for d, ci in zip(table.datasets, r.intervals)}}
                     for r in table.rows]}


def leaderboard_html(table: Leaderboard) -> str:
    """HTML ``<table class="bop-table leaderboard">``, the best mean and the lowest time in bold."""
    esc = html.escape
    best_mean = max((r.mean for r in table.rows if r.mean is not None), default=None)
    best_t = min((r.sec_per_image for r in table.rows if r.sec_per_image is not None), default=None)
    head = "".join(f"<th>{esc(d)}</th>" for d in table.datasets)
    out = [f'<table class="bop-table leaderboard"><thead><tr><th>config</th><th>segmentation</th>{head}'
           f"<th>{esc(table.mean_label)}</th><th>s / image</th><th>FPS</th></tr></thead><tbody>"]
    for r in table.rows:
        cells = [f'<td class="cfg">{esc(r.config)}</td>', f'<td class="ens">{esc(r.ensemble)}</td>']
        for d, v, ci in zip(table.datasets, r.scores, r.intervals):
            if d not in table.with_gt:
                cells.append(f'<td class="num missing" title="no public test GT">{SUBMISSION_ONLY}</td>')
                continue
            text = fmt(v)
            if ci is not None and v is not None:
                text += f'<br><span class="ci">[{ci[0]:.3f}, {ci[1]:.3f}]</span>'
            cells.append(f'<td class="num">{text}</td>')
        for v, best, digits in ((r.mean, best_mean, 3), (r.sec_per_image, best_t, 3), (r.fps, None, 2)):
            bold = v is not None and best is not None and np.isclose(v, best, rtol=0, atol=1e-12)
            ci = r.mean_interval if v is r.mean and r.mean is not None else None
            extra = f'<br><span class="ci">[{ci[0]:.3f}, {ci[1]:.3f}]</span>' if ci is not None else ""
            cells.append(f'<td class="num">{"<b>" if bold else ""}{fmt(v, digits)}{"</b>" if bold else ""}{extra}</td>')
        out.append(f"<tr>{''.join(cells)}</tr>")
    out.append("</tbody></table>")
    return "\n".join(out)


def _plotted(table: Leaderboard) -> list[LeaderboardRow]:
    return [r for r in table.rows if r.mean is not None and r.fps is not None]


def leaderboard_figure(table: Leaderboard):
    """Plotly figure: one point per row, the mean score against FPS (log x)."""
    import plotly.graph_objects as go

    rows = _plotted(table)
    fig = go.Figure(go.Scatter(x=[r.fps for r in rows], y=[r.mean for r in rows], mode="markers+text",
                               text=[f"{r.config} · {r.ensemble}" for r in rows], textposition="top center",
                               marker=dict(size=12, color="#1f77b4", line=dict(color="white", width=1)),
                               hovertemplate="%{text}<br>FPS %{x:.3f}<br>mean %{y:.3f}<extra></extra>"))
    fig.update_xaxes(title_text="FPS (images / s)", type="log")
    fig.update_yaxes(title_text=table.mean_label)
    fig.update_layout(template="plotly_white", height=440, margin=dict(l=60, r=20, t=30, b=50))
    return fig


def leaderboard_png(table: Leaderboard, path: Path) -> Path:
    """The same scatter drawn with matplotlib to ``path``; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _plotted(table)
    fig, ax = plt.subplots(figsize=(6.5, 4.6))
    ax.scatter([r.fps for r in rows], [r.mean for r in rows], s=70, zorder=3)
    for r in rows:
        ax.annotate(f"{r.config} · {r.ensemble}", (r.fps, r.mean), fontsize=8, xytext=(4, 4),
                    textcoords="offset points")
    if rows:
        ax.set_xscale("log")
    ax.set_xlabel("FPS (images / s)")
    ax.set_ylabel(table.mean_label)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def leaderboard_section(runs: list[RunRecord], fig_dir: Path, data: dict, matches: dict | None = None):
    """The report's leaderboard section (a :class:`~bopbench.reports.page.Section`) for runs over two or more
    datasets, else None: one table per task and the scatter of its rows; ``data["leaderboard"]`` gets the tables."""
    from bopbench.reports.page import Section, figure_html

    tasks = sorted({r.task for r in runs})
    if len({r.dataset for r in runs}) < 2:
        return None
    body, tables = "", []
    for task in tasks:
        table = leaderboard(cells_from_runs([r for r in runs if r.task == task], matches))
        tables.append({"task": task, **leaderboard_json(table)})
        leaderboard_png(table, fig_dir / f"leaderboard_{task}.png")
        body += (f"<h3>{html.escape(task)} — {html.escape(table.score_name)}</h3>" + leaderboard_html(table)
                 + figure_html(leaderboard_figure(table), f"fig-leaderboard-{task}"))
    data["leaderboard"] = tables
    return Section(
        "leaderboard", "Leaderboard",
        "One row per config × segmentation ensemble, as on the BOP leaderboard: the score on each dataset with its "
        "95% bootstrap interval over the images, the plain mean over the datasets with public test GT (the column "
        f"names them; a dataset without is <i>{SUBMISSION_ONLY}</i>: its score comes from the BOP evaluation "
        "server), the mean seconds per image over the row's datasets. Below the table: the mean score of each row "
        "against its images per second.", body, f"figures/leaderboard_{tasks[0]}.png")
