"""Ensemble comparison: accuracy and time per segmentation ensemble, and what each union gains.

A union is an ensemble tag with several members (``tight+bloated``). Its gain is measured
against its best member on the datasets where the union and every member were run with the
same config and task: ``gain = mean score(union) - mean score(best member)``, the best member
being the one with the highest mean score over those datasets.

Uncertainty (when the runs logged their per-image matching results, ``eval/matches.npz``): an
ensemble's score gets the percentile bootstrap interval over the images (over several datasets:
the images of each resampled independently, the mean of the datasets' scores); a gain gets the
paired bootstrap interval (union and member scored on the same resampled images) and the
fraction of resamples in which its sign flips. A gain whose interval excludes 0 is marked.
Without matching results, a single dataset's interval comes from the run's ``*_ci_*`` metrics.
"""
from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bopbench.core.errors import BopbenchError
from bopbench.reports.palette import ensemble_colors
from bopbench.reports.runs import MISSING, RunRecord, fmt, latest_per_key

PATTERNS: tuple[str, ...] = ("", "/", ".", "x", "-", "\\", "+", "|")


@dataclass(frozen=True)
class EnsembleStat:
    """Mean score (AR/AP) and seconds per image of one ensemble under one (task, config)."""

    task: str
    config: str
    ensemble: str
    score_name: str
    mean_score: float | None
    mean_sec_per_image: float | None
    datasets: tuple[str, ...]
    ci_low: float | None = None
    ci_high: float | None = None


@dataclass(frozen=True)
class UnionGain:
    """Gain of a union over its best member (``None`` fields when no dataset matches)."""

    task: str
    config: str
    union: str
    best_member: str | None
    union_score: float | None
    member_score: float | None
    gain: float | None
    time_ratio: float | None  # union s/image / best member s/image
    datasets: tuple[str, ...]
    note: str = ""
    gain_low: float | None = None  # paired bootstrap interval of the gain
    gain_high: float | None = None
    flip_fraction: float | None = None  # resamples whose gain has not the observed sign

    @property
    def excludes_zero(self) -> bool:
        """The gain's interval lies strictly on one side of 0 (a gain, or a loss, beyond noise)."""
        return self.gain_low is not None and (self.gain_low > 0.0 or self.gain_high < 0.0)


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def _mean_draws(rs: list[RunRecord], matches: dict, settings) -> np.ndarray | None:
    """(B,) bootstrap draws of the mean score over the runs' datasets, or None when a run lacks
    matching results. One dataset: the resamples of the run's own interval (seed offset 0: the
    logged interval, and the gain `bopbench compare` prints); several: each dataset resampled with
    its own seed offset (independent), so paired runs of one dataset still share resamples."""
    from bopbench.evaluation.bootstrap import dataset_seed_offset, score_draws

    if not rs or any(r.run_id not in matches or r.score is None for r in rs):
        return None
    draws = []
    for r in sorted(rs, key=lambda r: r.dataset):
        try:
            offset = dataset_seed_offset(r.dataset) if len(rs) > 1 else 0
            draws.append(score_draws(matches[r.run_id], r.score_name, settings, offset)[1])
        except BopbenchError:
            return None
    return np.mean(np.stack(draws), axis=0)


def ensemble_stats(runs: list[RunRecord], matches: dict | None = None, settings=None) -> list[EnsembleStat]:
    """Per (task, config, ensemble): mean score (with its interval) and mean s/image over the latest runs.

    ``matches``: ``{run_id: matching results}`` (see :func:`bopbench.reports.runs.download_matches`);
    ``settings``: :class:`~bopbench.evaluation.bootstrap.BootstrapSettings` (default B = 1000).
    """
    from bopbench.evaluation.bootstrap import BootstrapSettings, percentile_interval

    settings = settings or BootstrapSettings()
    matches = matches or {}
    latest = latest_per_key(runs)
    groups: dict[tuple[str, str, str], list[RunRecord]] = {}
    for r in latest:
        groups.setdefault((r.task, r.config, r.ensemble), []).append(r)
    out = []
    for (task, config, ens), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2].count("+"), kv[0][2])):
        lo = hi = None
        draws = _mean_draws([r for r in rs if r.score is not None], matches, settings)
        if draws is not None:
            lo, hi = percentile_interval(draws, settings.level)
            lo, hi = (lo, hi) if np.isfinite(lo) and np.isfinite(hi) else (None, None)
        elif len(rs) == 1 and rs[0].interval() is not None:
            lo, hi = rs[0].interval()
        out.append(EnsembleStat(task, config, ens, rs[0].score_name, _mean([r.score for r in rs]),
                                _mean([r.sec_per_image for r in rs]), tuple(sorted(r.dataset for r in rs)), lo, hi))
    return out


def union_gains(runs: list[RunRecord], matches: dict | None = None, settings=None) -> list[UnionGain]:
    """One :class:`UnionGain` per union ensemble per (task, config); with ``matches`` (as for
    :func:`ensemble_stats`) the gain gets its paired bootstrap interval and sign-flip fraction."""
    from bopbench.evaluation.bootstrap import BootstrapSettings, percentile_interval

    settings = settings or BootstrapSettings()
    matches = matches or {}
    latest = latest_per_key(runs)
    by_key = {(r.task, r.config, r.ensemble, r.dataset): r for r in latest}
    unions = sorted({(r.task, r.config, r.ensemble) for r in latest if r.is_union})
    out = []
    for task, config, union in unions:
        members = tuple(dict.fromkeys(union.split("+")))
        u_runs = {d: r for (t, c, e, d), r in by_key.items() if (t, c, e) == (task, config, union) and r.score is not None}
        matched = []
        for d in sorted(u_runs):
            ms = [by_key.get((task, config, m, d)) for m in members]
            if all(m is not None and m.score is not None for m in ms):
                matched.append(d)
        if not matched:
            absent = [m for m in members if not any((task, config, m, d) in by_key for d in u_runs)]
            note = (f"no run of member(s) {', '.join(absent)} with config {config!r}" if absent
                    else "no dataset where the union and all members have a score")
            out.append(UnionGain(task, config, union, None, None, None, None, None, (), note))
            continue
        u_score = float(np.mean([u_runs[d].score for d in matched]))
        member_scores = {m: float(np.mean([by_key[(task, config, m, d)].score for d in matched])) for m in members}
        best = max(members, key=lambda m: member_scores[m])
        u_time = _mean([u_runs[d].sec_per_image for d in matched])
        b_time = _mean([by_key[(task, config, best, d)].sec_per_image for d in matched])
        ratio = u_time / b_time if u_time is not None and b_time else None
        gain = u_score - member_scores[best]
        lo = hi = flip = None
        du = _mean_draws([u_runs[d] for d in matched], matches, settings)
        db = _mean_draws([by_key[(task, config, best, d)] for d in matched], matches, settings)
        if du is not None and db is not None and _same_images([u_runs[d] for d in matched],
                                                                [by_key[(task, config, best, d)] for d in matched],
                                                                matches):
            diff = du - db
            lo, hi = percentile_interval(diff, settings.level)
            flip = float(np.mean(np.sign(diff) != np.sign(gain)))
        out.append(UnionGain(task, config, union, best, u_score, member_scores[best], gain, ratio, tuple(matched),
                             "", lo, hi, flip))
    return out


def _same_images(a: list[RunRecord], b: list[RunRecord], matches: dict) -> bool:
    """Each pair of runs (same dataset) was evaluated on the same images: pairable."""
    from bopbench.evaluation.bootstrap import check_paired

    try:
        for x, y in zip(a, b):
            check_paired(matches[x.run_id], matches[y.run_id])
    except BopbenchError:
        return False
    return True


def _interval_text(lo: float | None, hi: float | None, signed: bool = False) -> str:
    if lo is None or hi is None:
        return MISSING
    f = "+.3f" if signed else ".3f"
    return f"[{lo:{f}}, {hi:{f}}]"


def gains_html(gains: list[UnionGain]) -> str:
    """HTML table of the union gains with their paired intervals: positive gains green, negative
    red; a gain whose interval excludes 0 is marked ``*`` (class ``sig``)."""
    if not gains:
        return '<p class="note">No union ensembles (tags like <code>a+b</code>) among the runs.</p>'
    esc = html.escape
    rows = []
    for g in gains:
        if g.gain is None:
            cls, gain = "missing", MISSING
        else:
            cls = "pos" if g.gain > 0 else ("neg" if g.gain < 0 else "")
            gain = f"{g.gain:+.3f}" + ("*" if g.excludes_zero else "")
            cls += " sig" if g.excludes_zero else ""
        ratio = MISSING if g.time_ratio is None else f"×{g.time_ratio:.2f}"
        flip = MISSING if g.flip_fraction is None else f"{g.flip_fraction:.3f}"
        rows.append(f"<tr><td>{esc(g.task)}</td><td>{esc(g.config)}</td><td><b>{esc(g.union)}</b></td>"
                    f"<td>{esc(g.best_member or MISSING)}</td><td class='num'>{fmt(g.union_score)}</td>"
                    f"<td class='num'>{fmt(g.member_score)}</td><td class='num {cls}'>{gain}</td>"
                    f"<td class='num ci'>{_interval_text(g.gain_low, g.gain_high, True)}</td>"
                    f"<td class='num'>{flip}</td>"
                    f"<td class='num'>{ratio}</td><td>{esc(', '.join(g.datasets) or g.note)}</td></tr>")
    return ("<table class='bop-table gains'><thead><tr><th>task</th><th>config</th><th>union</th><th>best member</th>"
            "<th>union score</th><th>member score</th><th>gain</th><th>95% interval of the gain</th>"
            "<th>sign flips</th><th>time ratio</th><th>datasets</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>"
            "<p class='explain'>* the paired bootstrap interval of the gain excludes 0. Sign flips: the fraction "
            "of resampled image sets in which the gain has not the observed sign. A dash: the runs logged no "
            "per-image matching results (<code>eval/matches.npz</code>), so no paired interval.</p>")


def stats_html(stats: list[EnsembleStat]) -> str:
    """HTML table of every ensemble's mean score with its interval and its seconds per image."""
    if not stats:
        return ""
    esc = html.escape
    rows = [f"<tr><td>{esc(s.task)}</td><td>{esc(s.config)}</td><td><b>{esc(s.ensemble)}</b></td>"
            f"<td>{esc(s.score_name)}</td><td class='num'>{fmt(s.mean_score)}</td>"
            f"<td class='num ci'>{_interval_text(s.ci_low, s.ci_high)}</td>"
            f"<td class='num'>{fmt(s.mean_sec_per_image)}</td><td>{esc(', '.join(s.datasets))}</td></tr>"
            for s in stats]
    return ("<table class='bop-table ens-stats'><thead><tr><th>task</th><th>config</th><th>ensemble</th>"
            "<th>metric</th><th>mean score</th><th>95% interval</th><th>s / image</th><th>datasets</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>")


def _layout_groups(stats: list[EnsembleStat]):
    tasks = sorted({s.task for s in stats})
    configs = sorted({s.config for s in stats})
    ensembles = sorted({s.ensemble for s in stats}, key=lambda e: (e.count("+"), e))
    return tasks, configs, ensembles


def _error_arrays(stats: list[EnsembleStat]) -> tuple[list[float], list[float]]:
    """Plotly's asymmetric error bars (``array`` up, ``arrayminus`` down); 0 without an interval."""
    up = [s.ci_high - s.mean_score if s.ci_high is not None and s.mean_score is not None else 0.0 for s in stats]
    down = [s.mean_score - s.ci_low if s.ci_low is not None and s.mean_score is not None else 0.0 for s in stats]
    return up, down


def ensemble_figure(stats: list[EnsembleStat], gains: list[UnionGain]):
    """Plotly: per task a row of two bar charts (mean score, mean s/image) per ensemble.

    Bars are coloured by ensemble and hatched by config; union bars are annotated with their gain.
    """
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    tasks, configs, ensembles = _layout_groups(stats)
    colors = ensemble_colors(ensembles)
    titles = []
    for t in tasks:
        sn = next((s.score_name for s in stats if s.task == t), "AR")
        titles += [f"{t}: mean {sn}", f"{t}: seconds per image"]
    fig = make_subplots(rows=max(1, len(tasks)), cols=2, subplot_titles=titles or None, horizontal_spacing=0.1,
                        vertical_spacing=0.18)
    gain_of = {(g.task, g.config, g.union): g for g in gains}
    for ti, task in enumerate(tasks):
        for ci, cfg in enumerate(configs):
            row = {s.ensemble: s for s in stats if s.task == task and s.config == cfg}
            if not row:
                continue
            ens = [e for e in ensembles if e in row]
            pattern = PATTERNS[ci % len(PATTERNS)]
            texts = []
            for e in ens:
                g = gain_of.get((task, cfg, e))
                texts.append(f"{g.gain:+.3f}" + ("*" if g.excludes_zero else "")
                             if g is not None and g.gain is not None else "")
            common = dict(x=ens, name=cfg, legendgroup=cfg, offsetgroup=cfg,
                          marker=dict(color=[colors[e] for e in ens], pattern=dict(shape=pattern),
                                      line=dict(color="#333", width=0.5)))
            up, down = _error_arrays([row[e] for e in ens])
            fig.add_trace(go.Bar(y=[row[e].mean_score for e in ens], text=texts, textposition="outside",
                                 showlegend=ti == 0,
                                 error_y=dict(type="data", symmetric=False, array=up, arrayminus=down,
                                              color="#333", thickness=1.2, width=4),
                                 hovertext=[f"{e} · {cfg}<br>mean {row[e].score_name}: {fmt(row[e].mean_score)}"
                                            f"<br>95% interval: {_interval_text(row[e].ci_low, row[e].ci_high)}"
                                            f"<br>datasets: {', '.join(row[e].datasets)}" for e in ens],
                                 hoverinfo="text", **common), row=ti + 1, col=1)
            fig.add_trace(go.Bar(y=[row[e].mean_sec_per_image for e in ens], showlegend=False,
                                 hovertext=[f"{e} · {cfg}<br>s/image: {fmt(row[e].mean_sec_per_image)}" for e in ens],
                                 hoverinfo="text", **common), row=ti + 1, col=2)
        fig.update_yaxes(title_text="score", rangemode="tozero", row=ti + 1, col=1)
        fig.update_yaxes(title_text="s / image", rangemode="tozero", row=ti + 1, col=2)
    fig.update_layout(template="plotly_white", barmode="group", height=max(380, 360 * len(tasks)),
                      legend=dict(title="config (hatching)"), margin=dict(l=60, r=20, t=50, b=60),
                      uniformtext=dict(minsize=9, mode="show"))
    return fig


def ensemble_png(stats: list[EnsembleStat], gains: list[UnionGain], path: Path) -> Path:
    """The ensemble comparison drawn with matplotlib to ``path``; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, configs, ensembles = _layout_groups(stats)
    colors = ensemble_colors(ensembles)
    gain_of = {(g.task, g.config, g.union): g for g in gains}
    fig, axes = plt.subplots(max(1, len(tasks)), 2, figsize=(12, 4.2 * max(1, len(tasks))), squeeze=False)
    hatches = ["", "//", "..", "xx", "--", "\\\\", "++", "||"]
    width = 0.8 / max(1, len(configs))
    for ti, task in enumerate(tasks):
        ax_s, ax_t = axes[ti]
        for ci, cfg in enumerate(configs):
            for ei, e in enumerate(ensembles):
                s = next((s for s in stats if (s.task, s.config, s.ensemble) == (task, cfg, e)), None)
                if s is None:
                    continue
                x = ei - 0.4 + width * (ci + 0.5)
                kw = dict(width=width, color=colors[e], hatch=hatches[ci % len(hatches)], edgecolor="#333", lw=0.5,
                          label=cfg if ei == 0 else None)
                if s.mean_score is not None:
                    ax_s.bar(x, s.mean_score, **kw)
                    if s.ci_low is not None:
                        ax_s.errorbar([x], [s.mean_score], yerr=[[s.mean_score - s.ci_low], [s.ci_high - s.mean_score]],
                                      fmt="none", ecolor="#333", elinewidth=1.0, capsize=3)
                    g = gain_of.get((task, cfg, e))
                    if g is not None and g.gain is not None:
                        top = s.ci_high if s.ci_high is not None else s.mean_score
                        ax_s.annotate(f"{g.gain:+.3f}" + ("*" if g.excludes_zero else ""), (x, top), ha="center",
                                      va="bottom", fontsize=8)
                if s.mean_sec_per_image is not None:
                    ax_t.bar(x, s.mean_sec_per_image, **kw)
        sn = next((s.score_name for s in stats if s.task == task), "AR")
        for ax, title in ((ax_s, f"{task}: mean {sn}"), (ax_t, f"{task}: seconds per image")):
            ax.set_xticks(range(len(ensembles)), ensembles, rotation=20, ha="right")
            ax.set_title(title)
            ax.grid(axis="y", alpha=0.3)
        # the legend on the score panel, or on the time panel when no run has a score (no GT: dashes)
        ax_leg = next((ax for ax in (ax_s, ax_t) if ax.get_legend_handles_labels()[0]), None)
        if configs and ax_leg is not None:
            ax_leg.legend(title="config", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
