"""Ensemble comparison: accuracy and time per segmentation ensemble, and what each union gains.

A union is an ensemble tag with several members (``tight+bloated``). Its gain is measured
against its best member on the datasets where the union and every member were run with the
same config and task: ``gain = mean score(union) - mean score(best member)``, the best member
being the one with the highest mean score over those datasets.
"""
from __future__ import annotations

import html
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


def _mean(values: list[float | None]) -> float | None:
    v = [x for x in values if x is not None]
    return float(np.mean(v)) if v else None


def ensemble_stats(runs: list[RunRecord]) -> list[EnsembleStat]:
    """Per (task, config, ensemble): mean score and mean s/image over the latest runs."""
    latest = latest_per_key(runs)
    groups: dict[tuple[str, str, str], list[RunRecord]] = {}
    for r in latest:
        groups.setdefault((r.task, r.config, r.ensemble), []).append(r)
    out = []
    for (task, config, ens), rs in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1], kv[0][2].count("+"), kv[0][2])):
        out.append(EnsembleStat(task, config, ens, rs[0].score_name, _mean([r.score for r in rs]),
                                _mean([r.sec_per_image for r in rs]), tuple(sorted(r.dataset for r in rs))))
    return out


def union_gains(runs: list[RunRecord]) -> list[UnionGain]:
    """One :class:`UnionGain` per union ensemble per (task, config)."""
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
        out.append(UnionGain(task, config, union, best, u_score, member_scores[best], u_score - member_scores[best],
                             ratio, tuple(matched)))
    return out


def gains_html(gains: list[UnionGain]) -> str:
    """HTML table of the union gains (positive gains green, negative red)."""
    if not gains:
        return '<p class="note">No union ensembles (tags like <code>a+b</code>) among the runs.</p>'
    esc = html.escape
    rows = []
    for g in gains:
        if g.gain is None:
            cls, gain = "missing", MISSING
        else:
            cls = "pos" if g.gain > 0 else ("neg" if g.gain < 0 else "")
            gain = f"{g.gain:+.3f}"
        ratio = MISSING if g.time_ratio is None else f"×{g.time_ratio:.2f}"
        rows.append(f"<tr><td>{esc(g.task)}</td><td>{esc(g.config)}</td><td><b>{esc(g.union)}</b></td>"
                    f"<td>{esc(g.best_member or MISSING)}</td><td class='num'>{fmt(g.union_score)}</td>"
                    f"<td class='num'>{fmt(g.member_score)}</td><td class='num {cls}'>{gain}</td>"
                    f"<td class='num'>{ratio}</td><td>{esc(', '.join(g.datasets) or g.note)}</td></tr>")
    return ("<table class='bop-table gains'><thead><tr><th>task</th><th>config</th><th>union</th><th>best member</th>"
            "<th>union score</th><th>member score</th><th>gain</th><th>time ratio</th><th>datasets</th></tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>")


def _layout_groups(stats: list[EnsembleStat]):
    tasks = sorted({s.task for s in stats})
    configs = sorted({s.config for s in stats})
    ensembles = sorted({s.ensemble for s in stats}, key=lambda e: (e.count("+"), e))
    return tasks, configs, ensembles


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
                texts.append(f"{g.gain:+.3f}" if g is not None and g.gain is not None else "")
            common = dict(x=ens, name=cfg, legendgroup=cfg, offsetgroup=cfg,
                          marker=dict(color=[colors[e] for e in ens], pattern=dict(shape=pattern),
                                      line=dict(color="#333", width=0.5)))
            fig.add_trace(go.Bar(y=[row[e].mean_score for e in ens], text=texts, textposition="outside",
                                 showlegend=ti == 0,
                                 hovertext=[f"{e} · {cfg}<br>mean {row[e].score_name}: {fmt(row[e].mean_score)}"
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
                    g = gain_of.get((task, cfg, e))
                    if g is not None and g.gain is not None:
                        ax_s.annotate(f"{g.gain:+.3f}", (x, s.mean_score), ha="center", va="bottom", fontsize=8)
                if s.mean_sec_per_image is not None:
                    ax_t.bar(x, s.mean_sec_per_image, **kw)
        sn = next((s.score_name for s in stats if s.task == task), "AR")
        for ax, title in ((ax_s, f"{task}: mean {sn}"), (ax_t, f"{task}: seconds per image")):
            ax.set_xticks(range(len(ensembles)), ensembles, rotation=20, ha="right")
            ax.set_title(title)
            ax.grid(axis="y", alpha=0.3)
        if configs:
            ax_s.legend(title="config", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
