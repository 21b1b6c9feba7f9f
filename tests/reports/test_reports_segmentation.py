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
