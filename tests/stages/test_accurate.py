"""FreeZeV2-Accurate: render-and-compare scoring, SAR, symmetry-aware hypotheses, and the preset end to end."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import stages_helpers as h
from bopbench.core.errors import ConfigError
from bopbench.core.transforms import axis_angle_to_R
from bopbench.stages.config import MatchingConfig, MethodConfig, RefinementConfig, TargetConfig
from bopbench.stages.matching import equivalent_poses, pose_symmetries
from bopbench.stages.refinement import (AppearanceInputs, _rendered_finals, _Renders, final_score, refined_pose,
                                        render_scores, sar_rotations, visual_agreement)
from bopbench.stages.target_features import target_features


@pytest.fixture(scope="module")
def view():
    """The two-box mesh rendered at a known pose, its small query and its target features (oracle mask)."""
    rgb, depth, K, R, t, mask = h.rendered_view()
    q = h.small_query()
    vis, geo = h.backends()
    tf = target_features(rgb, depth, K, mask, q, TargetConfig(), vis, geo)
    app = AppearanceInputs(rgb=rgb, K=K, mask=mask, mesh=h.two_box_mesh(), mesh_key="two_box",
                           renderer=h.renderer(224, 224), visual=vis)
    return rgb, depth, K, R, t, mask, q, tf, app


def _rotated_about(R, t, centre, axis, deg):
    """The pose whose model is first rotated by ``deg`` about ``axis`` through ``centre`` (model frame)."""
    A = axis_angle_to_R(np.asarray(axis, float), np.radians(deg))
    return R @ A, t + R @ (centre - A @ centre)


def test_render_compare_true_pose_beats_30deg_and_02_diameter_off(view):
    *_, R, t, mask, q, tf, app = view
    c = np.asarray(q.points, np.float64).mean(0)
    off = [_rotated_about(R, t, c, ax, 30.0) for ax in np.eye(3)]
    off += [(R, t + 0.2 * q.diameter * ax) for ax in np.eye(3)]
    s = render_scores([(R, t)] + off, app, tf.box, RefinementConfig(render_compare=True))
    assert 0.0 <= min(s) and max(s) <= 1.0
    assert s[0] > 0.9, s
    assert all(s[0] > x + 0.05 for x in s[1:]), np.round(s, 3)
    # a pose that misses the mask entirely scores 0
    far = render_scores([(R, t + np.array([3.0, 0.0, 0.0]) * q.diameter)], app, tf.box, RefinementConfig())
    assert far[0] == 0.0


@pytest.mark.parametrize("s_coarse, n_rendered", [((0.8, 0.1, 0.05), 1), ((0.45, 0.5, 0.2), 2), ((0.5, 0.5, 0.5), 3)])
def test_rendered_finals_skips_only_hypotheses_that_cannot_win(view, s_coarse, n_rendered):
    """The screened hypotheses' S_final with S_render: those whose S_final without S_render is below the best
    rendered one are not rendered, and the winner is the one of rendering all of them (naive reference)."""
    *_, R, t, mask, q, tf, app = view
    cfg = RefinementConfig(render_compare=True)
    c = np.asarray(q.points, np.float64).mean(0)
    poses = [(R, t), _rotated_about(R, t, c, [0.0, 1.0, 0.0], 30.0), (R, t + 0.2 * q.diameter * np.eye(3)[0])]
    poses += [(R, t + 2.0 * q.diameter * np.eye(3)[1])]  # 4th: outside the render_hypotheses = 3 best
    s_coarse = s_coarse + (0.01,)
    scored = [dict(R=R_, t=t_, s_coarse=s, s_fine=1.0, s_icp=1.0, s_final=final_score(s, 1.0, 1.0, cfg))
              for (R_, t_), s in zip(poses, s_coarse)]
    finals = np.array([r["s_final"] for r in scored])
    render = _Renders(app, tf.box, cfg)
    out = _rendered_finals(scored, finals, render, cfg)
    naive = np.array(s_coarse) * np.array(render_scores(poses, app, tf.box, cfg))
    assert render.n == n_rendered
    done = out >= 0
    assert done.sum() == n_rendered and not done[3]
    assert np.allclose(out[done], naive[done], rtol=1e-6, atol=0)
    assert int(np.argmax(out)) == int(np.argmax(naive[:3])) == 0  # the true pose wins in every case
    assert (naive[:3][~done[:3]] < out.max()).all()


def test_refinement_inputs_render_with_the_configured_multisampling(view):
    """``render_msaa`` picks the cached 4x multisampled or single-sample crop renderer; S_render of the true pose
    stays high with either (only the edge pixels of the rendering differ)."""
    from bopbench.core.renderer import get_renderer
    from bopbench.core.rle import mask_to_rle
    from bopbench.stages.refinement import refinement_inputs
    from bopbench.stages.segmentation_ingestion import Candidate

    rgb, depth, K, R, t, mask, q, tf, app = view
    cand = Candidate(obj_id=1, segmenter="oracle", score=1.0, mask_rle=mask_to_rle(mask), bbox=(0, 0, 1, 1),
                     det_index=0)
    scores = {}
    for msaa in (True, False):
        cfg = MethodConfig(refinement=RefinementConfig(render_compare=True, render_msaa=msaa))
        kw = refinement_inputs(cfg, cand, None, (rgb, K), h.two_box_mesh(), "two_box", lambda: app.visual)
        assert kw["appearance"].renderer is get_renderer(224, 224, msaa)
        assert np.array_equal(kw["appearance"].mask, mask)
        (scores[msaa],) = render_scores([(R, t)], kw["appearance"], tf.box, cfg.refinement)
    assert min(scores.values()) > 0.9 and scores[True] != scores[False], scores


def _coarse_at(R, t, tf, q, s_feat=0.5, ratio=0.5):
    from test_refinement import make_coarse

    n = len(tf.points)
    corr = (np.arange(n, dtype=np.int64), np.zeros(n, np.int64), np.full(n, 0.5, np.float32))
    return replace(make_coarse(R, t, corr, q.diameter, s_feat=s_feat, ratio=ratio), n_query_points=len(q.points))


def test_refined_pose_multiplies_s_render_into_s_final(view):
    *_, R, t, mask, q, tf, app = view
    cfg = RefinementConfig(render_compare=True, delta=2.0)
    coarse = _coarse_at(R, t + np.array([2.0, -1.0, 1.0]), tf, q)
    ref = refined_pose(coarse, tf, q, cfg, appearance=app)
    assert ref.valid and ref.n_renders == 1 and 0.9 < ref.s_render <= 1.0
    assert ref.s_final == pytest.approx(final_score(ref.s_coarse, ref.s_fine, ref.s_icp, cfg, ref.s_render))
    plain = refined_pose(coarse, tf, q, RefinementConfig())
    assert plain.s_render == 1.0 and plain.n_renders == 0
    assert ref.s_final == pytest.approx(plain.s_final * ref.s_render ** 2, rel=1e-6)
    with pytest.raises(ConfigError, match="appearance"):
        refined_pose(coarse, tf, q, cfg)


@pytest.mark.parametrize("render", [False, True])
def test_sar_undoes_a_geometrically_symmetric_flip(view, render):
    """The two boxes are centred on the model's x axis: a 180-degree turn about it fits the depth exactly,
    only the texture tells. ICP keeps the flip; SAR turns it back (by the visual features or by rendering)."""
    rgb, depth, K, R, t, mask, q, tf, app = view
    c = np.asarray(q.points, np.float64).mean(0)
    Rf, tf_ = _rotated_about(R, t, c, [1.0, 0.0, 0.0], 180.0)
    coarse = _coarse_at(Rf, tf_, tf, q)
    base = RefinementConfig(render_compare=render)
    kw = dict(appearance=app) if render else {}
    stay = refined_pose(coarse, tf, q, base, **kw)
    sar = refined_pose(coarse, tf, q, replace(base, sar=True), **kw)
    pts = np.asarray(q.points, np.float64)

    def err(p):
        return float(np.linalg.norm((pts @ p.R.T + p.t) - (pts @ R.T + t), axis=1).max()) / q.diameter

    assert err(stay) > 0.3 and not stay.sar_rotated
    assert err(sar) < 0.05 and sar.sar_rotated
    assert visual_agreement(R, t, tf.points, tf.features, pts, q.features, 0.03 * q.diameter) > \
        visual_agreement(Rf, tf_, tf.points, tf.features, pts, q.features, 0.03 * q.diameter)


def test_sar_rotations_and_symmetry_equivalence():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * np.array([50.0, 20.0, 5.0]) + np.array([3.0, -2.0, 1.0])
    A, b = sar_rotations(pts, (90.0, 180.0, 270.0))
    assert A.shape == (9, 3, 3) and b.shape == (9, 3)
    c = pts.mean(0)
    assert np.allclose(np.einsum("gij,j->gi", A, c) + b, c)  # about axes through the centroid
    assert np.allclose(np.einsum("gij,gkj->gik", A, A), np.eye(3), atol=1e-12)
    # a box's 180-degree turns are equivalent to the identity modulo its symmetries; 90-degree ones are not
    from bopbench.datasets.synth_models import box_symmetries
    from bopbench.datasets.types import ObjectInfo

    box = ObjectInfo(obj_id=2, diameter=150.0, min_xyz=(0, 0, 0), size_xyz=(1, 1, 1),
                     symmetries_discrete=box_symmetries(), symmetries_continuous=())
    syms = pose_symmetries(box)
    R0, t0 = np.eye(3), np.array([0.0, 0.0, 500.0])
    turns = np.stack([axis_angle_to_R(np.array([1.0, 0, 0]), np.radians(a)) for a in (180.0, 90.0)])
    ts = np.tile(t0, (2, 1))
    assert equivalent_poses(R0, t0, turns, ts, syms, 15.0, 15.0).tolist() == [True, False]
    assert equivalent_poses(R0, t0, turns, ts, None, 15.0, 15.0).tolist() == [False, False]
    # a continuous symmetry about z makes every turn about z equivalent
    can = replace(box, symmetries_discrete=(), symmetries_continuous=({"axis": np.array([0, 0, 1.0]),
                                                                       "offset": np.zeros(3)},))
    z = np.stack([axis_angle_to_R(np.array([0, 0, 1.0]), np.radians(a)) for a in (17.0, 123.0, 301.0)])
    assert equivalent_poses(R0, t0, z, np.tile(t0, (3, 1)), pose_symmetries(can), 15.0, 15.0).all()


@pytest.mark.slow
def test_symmetric_box_sar_and_symmetry_aware_hypotheses_never_worse(tiny_synth_root):
    """On the tiny dataset's box with discrete symmetries (obj 2), oracle masks: SAR and the symmetry-aware
    hypotheses never make the MSSD worse than the plain chain, and the kept hypotheses differ modulo the
    box's symmetries."""
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.detections import read_detections
    from bopbench.evaluation.pose_error import mssd
    from bopbench.evaluation.symmetries import symmetry_transforms
    from bopbench.stages.pose_estimation import candidate_pose
    from bopbench.stages.query_caching import query_features
    from bopbench.stages.segmentation_ingestion import candidate_masks

    ds = BopDataset.open(tiny_synth_root, "synth")
    obj = ds.objects[2]
    assert len(obj.symmetries_discrete) == 3
    plain = MethodConfig(matching=MatchingConfig(symmetry_aware_hypotheses=False, ransac_iterations=3000))
    aware = replace(plain, matching=replace(plain.matching, symmetry_aware_hypotheses=True),
                    refinement=replace(plain.refinement, sar=True))
    vis, geo = h.backends()
    qcfg = replace(h.SMALL_QUERY, image_size=240, n_points=1500)
    q = query_features(ds.model(2), obj, qcfg, vis, geo, h.renderer(240, 240))
    cands = candidate_masks({"oracle": read_detections(ds.default_detections("oracle"))}, ds.targets_bop19(),
                            plain.ingestion, plain.task)
    pts, syms = ds.model_eval(2).vertices, symmetry_transforms(obj)
    n = 0
    for (scene_id, im_id), ic in sorted(cands.items()):
        rgb, depth, K = ds.rgb(scene_id, im_id), ds.depth_mm(scene_id, im_id), ds.camera(scene_id, im_id).K
        gts = [g for g in ds.gt(scene_id, im_id) if g.obj_id == 2]
        for c in ic.candidates:
            if c.obj_id != 2:
                continue
            a = candidate_pose(rgb, depth, K, c, q, plain, vis, geo)
            b = candidate_pose(rgb, depth, K, c, q, aware, vis, geo, obj=obj)
            if a.coarse is None:
                continue
            n += 1
            ea = min(mssd(a.refined.R, a.refined.t, g.R, g.t, pts, syms) for g in gts)
            eb = min(mssd(b.refined.R, b.refined.t, g.R, g.t, pts, syms) for g in gts)
            assert eb <= ea + 0.01 * obj.diameter, (scene_id, im_id, ea, eb)
            hR, ht = b.coarse.hyp_R, b.coarse.hyp_t
            for i in range(1, len(hR)):  # no kept hypothesis is equivalent to an earlier one
                assert not equivalent_poses(hR[i], ht[i], hR[:i], ht[:i], pose_symmetries(obj), 0.1 * q.diameter,
                                            15.0).any()
    assert n >= 4


@pytest.mark.slow
def test_freezev2_accurate_end_to_end_tiny(tiny_synth_root, tmp_path):
    """The freezev2-accurate preset through the whole pipeline (cached DAG, CSV, evaluation) on 3 images of the
    tiny synthetic dataset with oracle masks and a reduced query (for speed): every image posed, SAR and
    S_render in every refined pose, and the poses mostly right."""
    from bopbench.pipelines.cache import Cache
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.run import RunOptions, run_benchmark
    from bopbench.stages.refinement import RefinedPose

    fast = ["matching.ransac_iterations=2000", "query.n_points=1500", "query.icosphere_subdivisions=1",
            "query.min_views=5"]
    cfg = build_config("freezev2-accurate", fast)
    assert cfg.refinement.sar and cfg.refinement.render_compare and cfg.ingestion.m_rule == "times"
    opts = RunOptions(dataset="synth", bop_root=tiny_synth_root, ensembles=[("oracle",)], cfg=cfg,
                      out_dir=tmp_path / "out", cache_dir=tmp_path / "cache", metrics=("mssd", "mspd"),
                      limit_images=3, track=False, progress=False, threads=1)
    run = run_benchmark(opts)
    (res,) = run.results
    assert not res.failed and res.n_images == 3 and res.n_estimates >= 6
    # measured 2026-12-18 (tiny synthetic preset seed 0, these settings): AR_MSSD 1.000 over the 3 images'
    # 15 targets; the floor allows two targets lost entirely (1 - 2/15 = 0.867)
    assert res.metrics["AR_MSSD"] >= 0.85, res.metrics
    refined = [k for k, m in run.metas.items() if m.get("stage") == "refinement" and m.get("ok")
               and not m.get("skipped")]
    poses = [RefinedPose.from_arrays(Cache(opts.cache_dir).arrays(k)) for k in refined]
    assert poses and all(p.n_renders >= 1 and 0.0 <= p.s_render <= 1.0 for p in poses if p.valid)


def test_visual_weight_rescales_the_halves_of_the_fused_cosine():
    from bopbench.stages.fusion import l2n
    from bopbench.stages.matching import weighted_halves

    rng = np.random.default_rng(1)
    v, g = l2n(rng.normal(size=(20, 64))), l2n(rng.normal(size=(20, 64)))
    f = np.concatenate([v, g], axis=1) / np.sqrt(2.0)
    cv, cg = v[:10] @ v[10:].T, g[:10] @ g[10:].T
    for w in (0.0, 0.3, 0.5, 1.0):
        fw = weighted_halves(f, w)
        assert np.allclose(np.linalg.norm(fw, axis=1), 1.0, atol=1e-6)
        assert np.allclose(fw[:10] @ fw[10:].T, w * cv + (1 - w) * cg, atol=1e-6)
    assert np.array_equal(weighted_halves(f, 0.5), f.astype(np.float32))
