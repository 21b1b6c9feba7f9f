"""The report's segmentation panel (reports/segmentation.py) from tracked-run records."""
from __future__ import annotations

from bopbench.reports.runs import RunRecord
from bopbench.reports.segmentation import segmentation_figure, segmentation_png, segmentation_points


def _run(ens, **metrics):
    return RunRecord(run_id=ens * 8, run_name=ens, dataset="lmo", ensemble=ens, config="freezev2",
                     task="localization", metrics=metrics)


def test_points_figure_and_png(tmp_path):
    runs = [_run("sam", segAP=0.32, segAP_ci_low=0.3, segAP_ci_high=0.35, AR=0.65, AR_ci_low=0.6, AR_ci_high=0.7,
                 loss_share_correct=0.6, loss_share_wrong_pose=0.1, loss_share_no_mask=0.3, mask_ceiling=0.7),
            _run("gt", segAP=1.0, AR=0.9), _run("old", AR=0.5)]  # "old" scored no masks: left out
    pts = segmentation_points(runs)
    assert [p.ensemble for p in pts] == ["sam", "gt"]
    assert pts[0].shares == {"correct": 0.6, "wrong_pose": 0.1, "no_mask": 0.3} and pts[1].shares == {}
    fig = segmentation_figure(pts)
    names = [t.name for t in fig.data]
    assert names[:2] == [pts[0].label, pts[1].label] and names[2:] == ["correct", "wrong pose", "no mask"]
    assert list(fig.data[2].x) == [0.6]  # bars only for runs with loss classes
    assert segmentation_png(pts, tmp_path / "s.png").stat().st_size > 1000


def _loss(rows):
    return {"targets": {"fields": ["scene_id", "im_id", "obj_id", "gt_id", "class", "pose_from"],
                        "rows": [[1, 0, 5, g, c, "gt" if c == "nms" else "sam"] for g, c in enumerate(rows)]}}


def test_split_bars_sources_gains_and_picks():
    from bopbench.reports.seg_details import gain_rows, pick_targets, pose_sources_rows

    split = dict(loss_share_correct=0.5, loss_share_nms=0.1, loss_share_selection=0.05, loss_share_refinement=0.05,
                 loss_share_coarse=0.1, loss_share_no_mask=0.2, loss_share_wrong_pose=0.3)
    runs = [_run("sam", segAP=0.3, AR=0.6, **split),
            _run("sam+gt", segAP=0.5, AR=0.8, pose_share_sam=0.25, pose_share_gt=0.75, correct_share_sam=0.2,
                 correct_share_gt=0.8, **split),
            _run("gt", segAP=1.0, AR=0.9)]
    pts = segmentation_points(runs)
    assert list(pts[0].shares) == ["correct", "nms", "selection", "refinement", "coarse", "no_mask"]
    names = [t.name for t in segmentation_figure(pts).data][3:]
    assert names == ["correct", "wrong pose: NMS", "wrong pose: selection", "wrong pose: refinement",
                     "wrong pose: coarse", "no mask"]
    assert pose_sources_rows(runs) == [(runs[1].label, "sam", 0.25, 0.2), (runs[1].label, "gt", 0.75, 0.8)]
    losses = {runs[0].run_id: _loss(["correct", "no_mask", "coarse", "nms"]),
              runs[1].run_id: _loss(["nms", "correct", "correct", "nms"]),
              runs[2].run_id: _loss(["correct", "correct", "correct", "coarse"])}
    gains = gain_rows(runs, losses)  # sam -> sam+gt (+gt) and gt -> sam+gt (+sam); sam vs gt differ by two
    assert [(g["base"], g["added"], g["newly_correct"], g["lost"], g["lost_to_added"]) for g in gains] == [
        ("sam", "gt", 2, 1, 1), ("gt", "sam", 0, 1, 0)]
    picked = pick_targets(runs, losses, per_class=2)
    by_class = {}
    for k, r, t in picked:
        by_class.setdefault(k, []).append((r.ensemble, t[3]))
    assert by_class == {"correct": [("sam", 0), ("gt", 2)], "nms": [("sam", 3), ("sam+gt", 3)],
                        "coarse": [("sam", 2), ("gt", 3)], "no_mask": [("sam", 1)]}
