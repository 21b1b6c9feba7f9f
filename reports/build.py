"""``build_report``: the dashboard of a bench, from its tracked MLflow runs only.

Writes into ``out_dir``::

    index.html                  self-contained page (plotly.js inlined once, PNGs as data URIs)
    figures/leaderboard_<task>.png  mean score vs FPS of the leaderboard rows (runs over 2+ datasets)
    figures/scatter.png         AR vs FPS with the Pareto front
    figures/table_<task>.png    per-dataset table(s)
    figures/ensembles.png       ensemble comparison
    figures/stage_times.png     stage-time breakdown
    figures/recall.png          per-object recall heat map
    figures/segmentation.png    mask AP vs pose AR, loss classes per ensemble (runs that scored masks)
    overlays/overlay_*.png      qualitative overlays of one run
"""
from __future__ import annotations

import dataclasses
import datetime as _dt
import html
import logging
import shutil
import tempfile
from pathlib import Path

from bopbench.reports import ablations as abl_mod
from bopbench.reports import ensembles as ens_mod
from bopbench.reports import external as ext_mod
from bopbench.reports import overlays as ov_mod
from bopbench.reports import recall as rec_mod
from bopbench.reports import scatter as sc_mod
from bopbench.reports import stage_times as st_mod
from bopbench.reports import tables as tab_mod
from bopbench.reports.page import Section, figure_html, render_page
from bopbench.core.stage_names import STAGE_NAMES, StageName, per_image_stages
from bopbench.reports.runs import (MISSING, RunRecord, display_order, download_matches, fmt, latest_per_key, load_runs,
                                   unique_labels)

log = logging.getLogger(__name__)


def _runs_html(runs: list[RunRecord], stages: tuple[StageName, ...] = STAGE_NAMES) -> str:
    labels = unique_labels(runs)
    esc = html.escape
    stacked = per_image_stages(stages)
    cols = (["score", "95% interval", "FPS", "s / image", "p90 s", "max s"] + [s.name for s in stacked]
            + ["failed images", "images"])
    rows = []
    for r in runs:
        ci = r.interval()
        vals = [fmt(r.score), f"[{ci[0]:.3f}, {ci[1]:.3f}]" if ci else MISSING, fmt(r.fps, 2), fmt(r.sec_per_image),
                fmt(r.metrics.get("time_p90")), fmt(r.metrics.get("time_max"))]
        vals += [fmt(r.metrics.get(s.metric), 4) for s in stacked]
        vals += [fmt(r.metrics.get(k), 0) for k in ("failed_images", "n_images")]
        cells = "".join(f"<td class='num{' missing' if v == MISSING else ''}'>{v}</td>" for v in vals)
        rows.append(f"<tr><td>{esc(labels[r.run_id])}</td><td>{esc(r.task)}</td><td><code>{esc(r.run_id[:12])}</code></td>"
                    f"<td>{esc(r.score_name)}</td>{cells}</tr>")
    head = "".join(f"<th>{esc(c)}</th>" for c in cols)
    return (f"<table class='bop-table runs'><thead><tr><th>run</th><th>task</th><th>id</th><th>metric</th>{head}</tr>"
            f"</thead><tbody>{''.join(rows)}</tbody></table>")


@dataclasses.dataclass(frozen=True)
class _ReportInputs:
    """What the report's sections read; each section also writes its part of ``data`` (the page's JSON)."""

    runs: list
    fig_dir: Path
    ov_dir: Path
    data: dict
    tracking_uri: str
    dataset_root: Path | None
    overlay_target: object
    n_overlays: int
    stages: tuple
    downloaded: dict = dataclasses.field(default_factory=dict)  # the runs' matching results, read once


def _matches(x: _ReportInputs) -> dict:
    """``{run_id: matching results}`` of the latest runs (the paired and pooled intervals), downloaded once
    for every section that needs them."""
    if "matches" not in x.downloaded:
        with tempfile.TemporaryDirectory(prefix="bopbench-report-") as tmp:
            x.downloaded["matches"] = download_matches(x.tracking_uri, latest_per_key(x.runs), tmp)
    return x.downloaded["matches"]


def _scatter_section(x: _ReportInputs) -> Section:
    """Accuracy vs speed: AR (AP) against FPS with the Pareto front."""
    runs, fig_dir, data = x.runs, x.fig_dir, x.data
    sc = sc_mod.scatter_data(runs)
    sc_mod.scatter_png(sc, fig_dir / "scatter.png")
    body = figure_html(sc_mod.scatter_figure(sc), "fig-scatter")
    if sc.unplotted:
        items = "; ".join(f"{html.escape(lab)} ({html.escape(why)})" for lab, why in sc.unplotted)
        body += f'<p class="note">Not plotted (missing metrics, listed in the runs table below): {items}.</p>'
    section = Section(
        "scatter", "Accuracy vs speed",
        "Each point is one tracked run (one dataset × segmentation ensemble × config): its BOP score "
        "(AR for BOP19, AP for BOP24) against images per second, the vertical bar its 95% bootstrap interval "
        "over the images. Colour = segmentation ensemble, shape = "
        "config. Runs with a dark outline lie on the <b>Pareto front</b> (dashed): no other run is both more "
        "accurate and faster. Hover a point for its config.", body, "figures/scatter.png")
    data["scatter"] = [{"dataset": p.dataset, "task": p.task, "front": list(p.front),
                        "points": [{"run_id": q.run_id, "score": q.score, "fps": q.fps, "ensemble": q.ensemble,
                                    "config": q.config, "ci_low": q.ci_low, "ci_high": q.ci_high}
                                   for q in p.points]} for p in sc.panels]
    data["unplotted"] = [list(u) for u in sc.unplotted]
    return section


def _tables_section(x: _ReportInputs) -> Section:
    """Per-dataset tables of the score and the time per image."""
    runs, fig_dir, data = x.runs, x.fig_dir, x.data
    tables = tab_mod.dataset_tables(runs)
    body = ""
    for t in tables:
        tab_mod.table_png(t, fig_dir / f"table_{t.task}.png")
        body += f"<h3>{html.escape(t.task)} — {html.escape(t.score_name)}</h3>" + tab_mod.table_html(t)
    section = Section(
        "table", "Per-dataset results",
        "Score per dataset, the mean over the datasets and the mean seconds per image, grouped by "
        "segmentation ensemble (as in FreeZeV2's Table 3). The best value of each column is <b>bold</b> "
        "(highest score, lowest time); a dash marks a metric that was not logged (the mean and time need "
        "every dataset of the row). If a combination was run several times, its latest run is used.",
        body, f"figures/table_{tables[0].task}.png" if tables else None)
    data["tables"] = [{"task": t.task, "columns": list(t.columns), "rows": [list(r) for r in t.rows],
                       "values": [list(v) for v in t.values], "bold": sorted(list(b) for b in t.bold)} for t in tables]
    return section


def _ensembles_section(x: _ReportInputs) -> Section:
    """Segmentation ensembles: every subset with its interval, each union's gain."""
    runs, fig_dir, data = x.runs, x.fig_dir, x.data
    matches = _matches(x)
    stats = ens_mod.ensemble_stats(runs, matches)
    gains = ens_mod.union_gains(runs, matches)
    ens_mod.ensemble_png(stats, gains, fig_dir / "ensembles.png")
    body = (figure_html(ens_mod.ensemble_figure(stats, gains), "fig-ensembles") + ens_mod.gains_html(gains)
            + "<h3>Every ensemble</h3>" + ens_mod.stats_html(stats))
    section = Section(
        "ensembles", "Segmentation ensembles",
        "Mean score and mean seconds per image of each segmentation ensemble (bars coloured by ensemble, "
        "hatched by config), with the 95% bootstrap interval of the score over the images (error bars). "
        "A union (e.g. <code>a+b</code>) is compared with its best member on the datasets "
        "where both were run with the same config; bars average over the datasets each ensemble was run "
        "on (hover for the list). The number above a union's bar and the table give the "
        "gain in score, with its paired bootstrap interval (union and member scored on the same resampled "
        "images); <b>*</b> marks a gain whose interval excludes 0. The time ratio is what the union costs "
        "relative to that member.",
        body, "figures/ensembles.png")
    data["ensembles"] = [vars(s) | {"datasets": list(s.datasets)} for s in stats]
    data["gains"] = [vars(g) | {"datasets": list(g.datasets), "excludes_zero": g.excludes_zero} for g in gains]
    return section


def _ablations_section(x: _ReportInputs) -> Section | None:
    """The paper's ablations side by side, and our deviations from the paper reverted one at a time (when a bench
    ran them: ``bopbench bench --suite ablations`` / ``--suite deviations``)."""
    if not (abl_mod.ablation_tables(x.runs) or abl_mod.deviation_tables(x.runs)):
        return None
    matches = _matches(x)  # for the paired intervals
    abl = abl_mod.ablation_tables(x.runs, matches) + abl_mod.deviation_tables(x.runs, matches)
    section = Section(
        "ablations", "The paper's ablations",
        "FreeZeV2's Tables 4–5 reproduced, and our deviations from the paper reverted one at a time: one row "
        "per config, what it changes, our score with its 95% bootstrap interval and time per image, our change "
        "against the reference with its paired 95% interval, the paper's mean AR beside it, and a verdict from "
        "the paired interval (agrees / opposite / within noise; for a deviation: helps / hurts / within noise).",
        abl_mod.ablations_html(abl))
    x.data["ablations"] = abl_mod.ablations_data(abl)
    return section


def _stages_section(x: _ReportInputs) -> Section:
    """Where the time goes: the stage-time breakdown."""
    runs, fig_dir, data = x.runs, x.fig_dir, x.data
    st = st_mod.stage_times(runs, x.stages)
    st_mod.stage_png(st, fig_dir / "stage_times.png")
    body = figure_html(st_mod.stage_figure(st), "fig-stages")
    body += ext_mod.external_note_html(runs)
    missing = [f"{html.escape(st.labels[i])}: {', '.join(st.missing(i))}" for i in range(len(st.labels)) if st.missing(i)]
    if missing:
        body += f'<p class="note">Stages not logged (marked *; drawn as gaps): {"; ".join(missing)}.</p>'
    section = Section(
        "stages", "Where the time goes",
        f"Seconds per image spent in each online stage ({', '.join(st.names)}), stacked per run. Query caching renders and describes each object model once, "
        "offline; it is shown apart, in seconds per object.", body, "figures/stage_times.png")
    data["stage_times"] = {"run_ids": list(st.run_ids), "seconds": {k: list(v) for k, v in st.seconds.items()},
                           "query_caching": list(st.query_caching)}
    return section


def _recall_section(x: _ReportInputs) -> Section:
    """Per-object recall heat maps."""
    runs, fig_dir, data = x.runs, x.fig_dir, x.data
    panels = rec_mod.recall_panels(runs)
    if panels:
        rec_mod.recall_png(panels, fig_dir / "recall.png")
        body = figure_html(rec_mod.recall_figure(panels), "fig-recall")
    else:
        body = '<p class="note">No per-object recall (<code>recall_obj_&lt;id&gt;</code>) metrics were logged.</p>'
    section = Section(
        "recall", "Per-object recall",
        "Recall of each object (rows) in each run (columns), one map per dataset: dark cells show where a "
        "method fails. Grey cells with a dash: not logged.", body, "figures/recall.png" if panels else None)
    data["recall"] = [{"dataset": p.dataset, "obj_ids": list(p.obj_ids), "run_ids": list(p.run_ids),
                       "recall": [list(r) for r in p.recall]} for p in panels]
    return section


def _segmentation_section(x: _ReportInputs) -> Section | None:
    """The masks' AP against the poses' AR, and the loss classes per ensemble (runs that scored their masks)."""
    from bopbench.reports import segmentation as seg_mod
    from bopbench.reports.seg_details import details_html as seg_details_html

    points = seg_mod.segmentation_points(x.runs)
    if not points:
        return None
    seg_mod.segmentation_png(points, x.fig_dir / "segmentation.png")
    section = Section(
        "segmentation", "Segmentation: mask AP and what it costs the poses",
        "Left: each run's mask AP (BOP22 segmentation AP of its ensemble's masks as ingested) against its pose "
        "AR, both with their 95% bootstrap intervals over the images. Right: the share of the BOP19 targets "
        "posed correctly (MSSD &lt; 0.2·diameter), lost to a wrong pose from a good mask (IoU ≥ 0.5), or "
        "lost for want of a good mask; correct + wrong pose is the mask ceiling. A wrong pose is split by the "
        "stage that lost it: NMS (a good mask's refined pose was right), refinement (the refined coarse "
        "hypothesis was right), selection (another coarse hypothesis was right), coarse (none was).",
        figure_html(seg_mod.segmentation_figure(points), "fig-segmentation")
        + seg_details_html([r for r in x.runs if "segAP" in r.metrics], x.tracking_uri, x.dataset_root, x.ov_dir,
                           x.data), "figures/segmentation.png")
    x.data["segmentation"] = [{"label": p.label, "segAP": p.seg_ap, "AR": p.ar, "shares": p.shares,
                               "mask_ceiling": p.mask_ceiling} for p in points]
    return section


def _overlays_section(x: _ReportInputs) -> Section:
    """Qualitative overlays of one run."""
    data = x.data
    ovs = ov_mod.build_overlays(x.overlay_target, x.tracking_uri, x.dataset_root, x.ov_dir, x.n_overlays)
    if ovs.note:
        log.warning("report overlays: %s", ovs.note)
    section = Section(
        "overlays", "Qualitative results",
        "Left: each estimated model rendered at its estimated pose (translucent fill, contour) on the input "
        "image, labelled with its MSSD to the closest ground-truth instance of that object; green below "
        f"{ov_mod.GOOD_FRACTION:g}·diameter, amber below {ov_mod.FAIR_FRACTION:g}·diameter, red above. Right: "
        "the ground-truth poses rendered the same way.", ov_mod.overlays_html(ovs), None)
    data["overlays"] = ov_mod.overlays_data(ovs)
    return section


def _runs_section(x: _ReportInputs) -> Section:
    """Every run with its main metrics."""
    return Section("runs", "All runs",
                   "Every run of the report with its main metrics; a dash marks a metric that was not logged.",
                   _runs_html(x.runs, x.stages))


def _leaderboard_section(x: _ReportInputs) -> Section | None:
    from bopbench.reports.leaderboard import leaderboard_section

    if len({r.dataset for r in x.runs}) < 2:
        return None
    return leaderboard_section(x.runs, x.fig_dir, x.data, _matches(x))


_SECTIONS = (_leaderboard_section, _scatter_section, _tables_section, _ensembles_section, _segmentation_section, _ablations_section,
             _stages_section, _recall_section, _overlays_section, _runs_section)
"""The report's sections, in page order (each returns its Section, or None to leave it out)."""


def build_report(tracking_uri: str, experiment: str = "bopbench", runs_filter: str | None = None, *,
                 out_dir: Path, dataset_root: Path | None = None, overlay_run: str | None = None,
                 n_overlays: int = 4, stages: tuple[StageName, ...] = STAGE_NAMES) -> Path:
    """Build the report of ``experiment``'s child runs into ``out_dir``; return ``out_dir/index.html``.

    Args:
        tracking_uri: MLflow tracking URI of the bench (e.g. ``sqlite:///out/mlflow.db``).
        experiment: experiment name.
        runs_filter: None (all child runs), a parent run id, or an MLflow filter string
            (see :func:`bopbench.reports.runs.load_runs`).
        out_dir: output folder (created; previous figures/overlays in it are replaced).
        dataset_root: BOP_ROOT for the overlays' images; default: the run's ``dataset_root``
            (or ``bop_root``) param/tag. Without one, the overlay section says so.
        overlay_run: run id (or unique prefix / run name) for the overlays; default: best score.
        n_overlays: number of overlay images (0 = none).
        stages: the stage declarations of the stage-time figure and the runs table (default: the pipeline's).

    Raises:
        ReportError: unknown experiment, invalid filter, no matching run, unknown overlay run.
    """
    runs = display_order(load_runs(tracking_uri, experiment, runs_filter))
    out_dir = Path(out_dir)
    fig_dir, ov_dir = out_dir / "figures", out_dir / "overlays"
    for d in (fig_dir, ov_dir):
        if d.exists():
            shutil.rmtree(d)
        d.mkdir(parents=True)
    overlay_target = ov_mod.choose_run(runs, overlay_run)

    import plotly.offline

    data: dict = {"experiment": experiment, "tracking_uri": tracking_uri, "runs_filter": runs_filter,
                  "runs": [{"run_id": r.run_id, "label": r.label, "dataset": r.dataset, "ensemble": r.ensemble,
                            "config": r.config, "task": r.task, "metrics": r.metrics} for r in runs]}
    x = _ReportInputs(runs, fig_dir, ov_dir, data, tracking_uri, dataset_root, overlay_target, n_overlays, stages)
    sections = [sec for sec in (f(x) for f in _SECTIONS) if sec is not None]

    now = _dt.datetime.now().strftime("%Y-%m-%d %H:%M")
    esc = html.escape
    meta = (f"experiment <code>{esc(experiment)}</code> · store <code>{esc(tracking_uri)}</code> · "
            f"{len(runs)} runs" + (f" · filter <code>{esc(runs_filter)}</code>" if runs_filter else "") + f" · built {now}")
    page = render_page("bopbench report", meta, sections, data, plotly.offline.get_plotlyjs())
    index = out_dir / "index.html"
    index.write_text(page, encoding="utf-8")
    return index
