"""The segmentation panel's details: where each ensemble's poses come from, what adding a segmenter
gained, and overlays of a few targets of each loss class.

- pose sources: per run and segmenter of its ensemble, the share of its final poses
  (``pose_share_<segmenter>``) and of its correct ones (``correct_share_<segmenter>``), from the metrics;
- gains: for each pair of runs of one dataset and config whose ensembles differ by one segmenter, the
  targets newly correct with it and those lost (correct without it, not with it; of those, how many
  to a pose of the added segmenter:
  :func:`bopbench.evaluation.loss_classes.ensemble_gain`), from the runs' ``eval/evaluation.json``;
- class overlays: for each loss class up to ``per_class`` targets (spread over the runs and their
  targets): the image with the run's final poses of the target's object (left) and the target's GT pose
  (right), drawn by :mod:`bopbench.reports.overlays`.
"""
from __future__ import annotations

import base64
import html
from pathlib import Path

import numpy as np

from bopbench.reports.runs import RunRecord, download_losses
from bopbench.reports.segmentation import LOSS_CLASSES, class_label

def pose_sources_rows(runs: list[RunRecord]) -> list[tuple[str, str, float | None, float | None]]:
    """``(run label, segmenter, share of the final poses, share of the correct poses)`` of each union's segmenters."""
    rows = []
    for r in runs:
        for s in (r.members if len(r.members) > 1 else ()):
            m = r.metrics
            rows.append((r.label, s, m.get(f"pose_share_{s}"), m.get(f"correct_share_{s}")))
    return rows


def gain_rows(runs: list[RunRecord], losses: dict[str, dict]) -> list[dict]:
    """One row per pair of runs (same dataset and config) whose ensembles differ by one added segmenter."""
    from bopbench.evaluation.loss_classes import ensemble_gain

    have = [r for r in runs if r.run_id in losses]
    rows = []
    for a in have:
        for b in have:
            added = set(b.members) - set(a.members)
            if (a.dataset, a.config) == (b.dataset, b.config) and set(a.members) < set(b.members) and len(added) == 1:
                s = added.pop()
                g = ensemble_gain(losses[a.run_id], losses[b.run_id], s)
                rows.append({"base": a.ensemble, "with": b.ensemble, "added": s, "dataset": a.dataset,
                             "config": a.config, **g})
    return rows


def pick_targets(runs: list[RunRecord], losses: dict[str, dict], per_class: int) -> list[tuple[str, RunRecord, tuple]]:
    """``(class, run, (scene_id, im_id, obj_id, gt_id))``: up to ``per_class`` targets of each class,
    spread evenly over the runs' targets of that class."""
    from bopbench.evaluation.loss_classes import target_classes

    out = []
    for k in LOSS_CLASSES:
        found = [(r, t) for r in runs if r.run_id in losses for t, (c, _) in target_classes(losses[r.run_id]).items()
                 if c == k]
        if found and per_class > 0:
            idx = np.unique(np.round(np.linspace(0, len(found) - 1, min(per_class, len(found)))).astype(int))
            out += [(k, *found[i]) for i in idx]
    return out


def _table(head: list[str], rows: list[list[str]]) -> str:
    esc = html.escape
    th = "".join(f"<th>{esc(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{esc(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table class='bop-table'><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def _pct(v) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def details_html(runs: list[RunRecord], tracking_uri: str, dataset_root: Path | None, out_dir: Path,
                 data: dict, per_class: int = 2) -> str:
    """The HTML of the details (tables, overlays); their data goes into ``data["segmentation_details"]``."""
    losses = download_losses(tracking_uri, runs, out_dir / "artifacts")
    src, gains = pose_sources_rows(runs), gain_rows(runs, losses)
    parts = []
    if src:
        parts.append("<h3>Where the poses come from</h3>" + _table(
            ["run", "segmenter", "share of the final poses", "share of the correct poses"],
            [[lab, s, _pct(p), _pct(c)] for lab, s, p, c in src]))
    if gains:
        parts.append("<h3>What adding a segmenter gained</h3>" + _table(
            ["dataset", "config", "ensemble", "+ segmenter", "targets newly correct", "targets lost",
             "of them to its pose", "net"],
            [[g["dataset"], g["config"], g["base"], g["added"], g["newly_correct"], g["lost"], g["lost_to_added"],
              g["net"]]
             for g in gains]))
    shown = class_overlays(pick_targets(runs, losses, per_class), tracking_uri, dataset_root, out_dir)
    parts.append(shown[0])
    data["segmentation_details"] = {"pose_sources": [list(r) for r in src], "gains": gains, "overlays": shown[1]}
    return "".join(parts)


def class_overlays(picked: list, tracking_uri: str, dataset_root: Path | None, out_dir: Path) -> tuple[str, list]:
    """``(html, data)`` of the overlays of the picked targets (a note instead when they cannot be drawn)."""
    from bopbench.core.errors import BopbenchError
    from bopbench.reports.overlays import resolve_dataset_root

    if not picked:
        return "", []
    root = resolve_dataset_root(picked[0][1], dataset_root)
    if root is None:
        return "<p class='note'>Overlays of the loss classes: no dataset root (pass --dataset-root).</p>", []
    try:
        drawn = _draw(picked, tracking_uri, root, out_dir)
    except (BopbenchError, ImportError, OSError, RuntimeError, ValueError, KeyError) as exc:
        return f"<p class='note'>Overlays of the loss classes skipped: {html.escape(str(exc))}</p>", []
    figs = []
    for (k, run, t), path in drawn:
        b64 = base64.b64encode(path.read_bytes()).decode("ascii")
        figs.append(f'<figure class="overlay"><img alt="{html.escape(k)}" src="data:image/png;base64,{b64}">'
                    f"<figcaption>{html.escape(class_label(k))} — {html.escape(run.label)}: scene {t[0]}, image "
                    f"{t[1]}, object {t[2]}, GT instance {t[3]}</figcaption></figure>")
    data = [{"class": k, "run_id": run.run_id, "target": list(t), "png": p.name} for (k, run, t), p in drawn]
    return "<h3>A few targets of each class</h3><div class='overlays'>" + "".join(figs) + "</div>", data


def _draw(picked: list, tracking_uri: str, root: Path, out_dir: Path) -> list:
    """Render each picked target: the run's final poses of its object | its GT pose."""
    from bopbench.core.renderer import Renderer
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import read_results_csv
    from bopbench.reports.overlays import _BAD, _GOOD, _compose_png, overlay_image
    from bopbench.reports.runs import download_results_csv

    out, csvs, renderers, sets = [], {}, {}, {}
    try:
        for k, run, (s, im, o, g) in picked:
            ds = sets.get(run.dataset) or sets.setdefault(run.dataset, BopDataset.open(root, run.dataset))
            if run.run_id not in csvs:
                csv = download_results_csv(tracking_uri, run.run_id, out_dir / "artifacts" / run.run_id)
                csvs[run.run_id] = read_results_csv(csv, obj_ids=ds.obj_ids)
            ests = [e for e in csvs[run.run_id] if (e.scene_id, e.im_id, e.obj_id) == (s, im, o)]
            rgb, K, gt = ds.rgb(s, im), ds.camera(s, im).K, ds.gt(s, im)[g]
            ren = renderers.get((run.dataset, rgb.shape))
            if ren is None:
                ren = renderers[(run.dataset, rgb.shape)] = Renderer(rgb.shape[1], rgb.shape[0])
            if not ren.has_mesh(o):
                ren.add_mesh(o, ds.model(o))
            color = _GOOD if k == "correct" else _BAD
            left = overlay_image(ren, rgb, [(o, e.R, e.t) for e in ests], K, [color] * len(ests))
            right = overlay_image(ren, rgb, [(o, gt.R, gt.t)], K, [(0, 114, 178)])
            path = out_dir / f"lossclass_{k}_{run.run_id[:8]}_{s:06d}_{im:06d}_{o}_{g}.png"
            _compose_png(left, right, [], [gt], K, f"{class_label(k)} — {run.label}", path)
            out.append(((k, run, (s, im, o, g)), path))
    finally:
        for ren in renderers.values():
            ren.close()
    return out
