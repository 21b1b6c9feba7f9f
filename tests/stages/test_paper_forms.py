"""The paper's forms of the choices the offline default makes otherwise (the ``freezev2-paper`` preset's values):
Eq. 5 summed over every inlier pair, no PCA of the geometric descriptors, the geometric support P_T^dense, no
depth filter, ICP of all of P_Q."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

import stages_helpers as h
from bopbench.core.errors import ConfigError
from bopbench.stages.backends.pointcloud import estimate_normals
from bopbench.stages.config import MatchingConfig, RefinementConfig, TargetConfig
from bopbench.stages.fusion import fused_features, identity_basis, l2n
from bopbench.stages.matching import _corr_design, coarse_pose, pose_scores, score_hypotheses
from bopbench.stages.refinement import refined_pose
from bopbench.stages.target_features import target_features

# two target points, k = 2 query neighbours each; at the identity pose point 0's two neighbours and one of point
# 1's are inliers (cos 0.9, 0.8 and 0.5), point 1's other neighbour (cos 0.7) lies 50 mm away
P_T = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
P_Q = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [100.0, 0.0, 0.0], [100.0, 50.0, 0.0]])
CORR = (np.array([0, 0, 1, 1]), np.array([0, 1, 2, 3]), np.array([0.9, 0.8, 0.5, 0.7], np.float32))


@pytest.mark.parametrize("form, expected", [("best", (0.9 + 0.5) / 2), ("sum", (0.9 + 0.8 + 0.5) / 2)])
def test_s_feat_counts_the_best_inlier_or_every_inlier_pair(form, expected):
    s_feat, ratio, n_in, n_in_corr = pose_scores(np.eye(3), np.zeros(3), P_T, P_Q, *CORR, 2, 10.0, form)
    assert s_feat == pytest.approx(expected) and (ratio, n_in, n_in_corr) == (1.0, 2, 3)
    # the batched GEMM scoring of RANSAC gives the same score
    design = _corr_design(torch.tensor(P_T[CORR[0]], dtype=torch.float32), torch.tensor(P_Q[CORR[1]],
                                                                                          dtype=torch.float32))
    got = score_hypotheses(torch.eye(3)[None], torch.zeros(1, 3), design, torch.from_numpy(CORR[2]), 2, 2, 10.0,
                           "feature", form)
    assert float(got[0]) == pytest.approx(expected, abs=1e-6)


def test_the_sum_form_reaches_refinements_fine_score():
    """matching.s_feat_form travels with the coarse pose: S_feat^fine is Eq. 5 in the same form."""
    rng = np.random.default_rng(3)
    base = rng.uniform(-40, 40, (150, 3))
    f0 = rng.normal(size=(150, 16))
    # every query point has a near-duplicate 1 mm away with a near-equal feature: both inliers at the true pose
    pq = np.concatenate([base, base + [1.0, 0.0, 0.0]])
    feats = l2n(np.concatenate([f0, f0 + 0.05 * rng.normal(size=f0.shape)]))
    t = np.array([0.0, 0.0, 500.0])
    query = h.make_query(pq, feats, diameter=120.0)
    target = h.make_target(pq[:60] + t, feats[:60], dense_points=pq + t)
    cfg = MatchingConfig(k=3, ransac_iterations=2000, ransac_min_valid=0, n_hypotheses=1, s_feat_form="sum")
    coarse = coarse_pose(target, query, cfg, seed=0)
    assert coarse.valid and coarse.s_feat_form == "sum"
    corr = (coarse.corr_target_idx, coarse.corr_query_idx, coarse.corr_cos)
    best, *_ = pose_scores(coarse.R, coarse.t, target.points, pq, *corr, 60, coarse.tau_inlier, "best")
    assert coarse.s_feat == pytest.approx(pose_scores(coarse.R, coarse.t, target.points, pq, *corr, 60,
                                                      coarse.tau_inlier, "sum")[0])
    assert coarse.s_feat > best  # near-duplicate neighbours (k = 3) are inliers too and add up
    fine = refined_pose(coarse, target, query, RefinementConfig(icp_visible_only=False))
    expect, *_ = pose_scores(fine.R, fine.t, target.points, pq, *corr, 60, coarse.tau_inlier, "sum")
    assert fine.s_fine == pytest.approx(expect) and fine.s_coarse == pytest.approx(coarse.s_feat)


def test_identity_basis_keeps_unit_descriptors_and_refuses_other_dimensions():
    rng = np.random.default_rng(0)
    geo = [l2n(rng.normal(size=(5, 32))) for _ in range(2)]  # unit vectors, as GeDi gives them
    vis = rng.normal(size=(5, 64)).astype(np.float32)
    from bopbench.stages.fusion import fit_pca

    f = fused_features(vis, geo, fit_pca(vis, 64), [identity_basis(32, 32), identity_basis(32, 32)])
    # the geometric half is the paper's norm(f_geo) of the two scales concatenated, unchanged otherwise
    np.testing.assert_allclose(f[:, 64:] * np.sqrt(2.0), l2n(np.concatenate(geo, axis=1)), atol=1e-6)
    with pytest.raises(ConfigError, match="query.geo_pca = false.*dimension 33 is not query.geo_dim = 32"):
        identity_basis(33, 32, "fpfh descriptors")


def test_no_depth_filter_keeps_far_masked_depth():
    rgb, depth, K, R, t, mask = h.rendered_view()
    q = h.small_query()
    far = depth.copy()
    v, u = np.nonzero(mask & (depth > 0))
    far[v[::7], u[::7]] += 3.0 * q.diameter  # mask pixels on a background far behind the object
    vis, geo = h.backends()
    cfg = TargetConfig(n_dense_points=10**6)
    kept = target_features(rgb, far, K, mask, q, cfg, vis, geo)
    every = target_features(rgb, far, K, mask, q, replace(cfg, depth_outlier_rel=0.0), vis, geo)
    z_far = float(np.median(depth[v, u])) + 2.0 * q.diameter
    assert kept.dense_points[:, 2].max() < z_far < every.dense_points[:, 2].max()
    assert every.n_dense == len(v) and kept.n_dense == len(v) - len(v[::7])


def test_geometric_support_dense_is_p_t_dense():
    rgb, depth, K, R, t, mask = h.rendered_view()
    q = h.small_query()
    vis, geo = h.backends()
    cfg = TargetConfig(n_dense_points=400)
    voxel = target_features(rgb, depth, K, mask, q, cfg, vis, geo)
    dense = target_features(rgb, depth, K, mask, q, replace(cfg, geo_support="dense"), vis, geo)
    half = voxel.features.shape[1] // 2
    np.testing.assert_array_equal(voxel.features[:, :half], dense.features[:, :half])  # the visual half
    assert not np.allclose(voxel.features[:, half:], dense.features[:, half:])
    # the geometric half: the descriptors of the feature points in P_T^dense (400 points), as for the query
    normals = estimate_normals(dense.dense_points, q.normal_radius_mm, towards=np.zeros(3))
    g = geo.describe_scales(dense.dense_points, normals, dense.points, q.geo_radii_mm)
    ref = fused_features(np.zeros((len(g[0]), q.vis_pca_components.shape[1]), np.float32), g, q.vis_pca, q.geo_pcas)
    np.testing.assert_allclose(dense.features[:, half:], ref[:, half:], atol=1e-6)


def test_icp_of_all_of_p_q():
    rng = np.random.default_rng(1)
    pq = rng.uniform(-40, 40, (500, 3))
    normals = l2n(rng.normal(size=(500, 3)))
    t = np.array([0.0, 0.0, 500.0])
    query = h.make_query(pq, l2n(rng.normal(size=(500, 8))), diameter=120.0, normals=normals)
    target = h.make_target(pq[:50] + t, query.features[:50], dense_points=pq + t)
    coarse = coarse_pose(target, query, MatchingConfig(k=1, ransac_iterations=500, ransac_min_valid=0,
                                                       n_hypotheses=1), seed=0)
    paper = RefinementConfig(icp_visible_only=False, icp_source_stride=1, icp_method="point_to_point",
                             icp_max_corr_rel=0.03)
    assert refined_pose(coarse, target, query, paper).n_icp_source == 500
    facing = refined_pose(coarse, target, query, replace(paper, icp_visible_only=True)).n_icp_source
    assert 100 < facing < 400  # random normals: about half face the camera
