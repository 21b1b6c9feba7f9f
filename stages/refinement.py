"""Pose refinement: ICP of the query cloud onto ``P_T^dense`` and the final score.

Paper, "Our method" → Pose Refinement:

- ICP (Open3D ``registration_icp``, point-to-plane by default (target normals from the 20
  nearest neighbours; point-to-point slides along smooth surfaces), point-to-point selectable)
  aligns the query points to the dense target cloud, starting at the coarse pose, with the
  correspondence distance ``cfg.icp_max_corr_rel * diameter``. Choice: with
  ``cfg.icp_visible_only`` (default) only the query points whose normal faces the camera at
  the coarse pose are ICP sources (a depth map can only see those; the far side would
  otherwise be pulled onto the near surface). Without normals all points are used.
- ``S_ICP`` (Eq. 6) = fraction of ALL query points within ``tau_icp = cfg.tau_icp_rel *
  diameter`` of the target cloud after ICP, ``|{...}| / |P_Q|`` as in the paper. With a full
  model only the visible part can match, so ``S_ICP`` is at most about 0.5 even for a perfect
  pose; the fraction over the camera-facing points is reported as ``s_icp_visible``.
- ``S_feat^fine``: Eq. 5 at the refined pose on the coarse stage's correspondences.
- ``S_final = S_coarse^alpha * S_fine^beta * S_ICP^gamma`` with ``0^0 = 1``. ``cfg.score ==
  "inliers"`` uses the inlier ratios over ``P_T^sparse`` instead of ``S_feat`` (ablation Row 2).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, fields

import numpy as np
import open3d as o3d

from bopbench.core.errors import ConfigError, DataError
from bopbench.stages.config import RefinementConfig
from bopbench.stages.matching import CoarsePose, _fields_equal, _get, _unpack, pose_scores, query_arrays, target_arrays

SCORES = ("feature", "inliers")
ICP_METHODS = ("point_to_point", "point_to_plane")
#: fewer ICP source or target points than this: keep the coarse pose (ICP is meaningless).
MIN_ICP_POINTS = 10
#: screening ICP runs (matching.n_hypotheses > 1) use every SCREEN_SOURCE_STRIDE-th source point.
SCREEN_SOURCE_STRIDE = 2


@dataclass(frozen=True, eq=False)
class RefinedPose:
    """The refined pose of one candidate mask, its scores and provenance.

    Attributes:
        R: (3, 3) float64 model -> camera; t: (3,) float64 mm.
        s_coarse, s_fine: ``S_feat`` (Eq. 5) at the coarse / refined pose, or the inlier
            ratios when ``score_kind == "inliers"``; s_icp: Eq. 6 over all of P_Q;
            s_final: Eq. 7; s_icp_visible: S_ICP over the camera-facing query points only.
        icp_fitness / icp_rmse: Open3D's (fraction of ICP sources with a correspondence, mm).
        n_icp_source: query points used as ICP sources; n_dense: |P_T^dense|.
        valid: False when the coarse pose was invalid (then every score is 0).
        seconds: wall time of this stage; coarse_seconds: of the coarse stage (diagnostic).
        obj_id, segmenter, mask_score, det_index, scene_id, im_id: passed through from the
            candidate (-1 / "" when unknown).
        diameter: mm; score_kind: "feature" | "inliers".
    """

    R: np.ndarray
    t: np.ndarray
    s_coarse: float
    s_fine: float
    s_icp: float
    s_final: float
    s_icp_visible: float
    icp_fitness: float
    icp_rmse: float
    n_icp_source: int
    n_dense: int
    valid: bool
    seconds: float
    coarse_seconds: float
    obj_id: int = -1
    segmenter: str = ""
    mask_score: float = -1.0
    det_index: int = -1
    scene_id: int = -1
    im_id: int = -1
    diameter: float = 0.0
    score_kind: str = "feature"

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (one 0-d array per scalar field)."""
        return {f.name: np.asarray(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "RefinedPose":
        """Inverse of :meth:`to_arrays`."""
        return cls(**_unpack(cls, d))

    def __eq__(self, other: object) -> bool:
        return _fields_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


def final_score(s_coarse: float, s_fine: float, s_icp: float, cfg: RefinementConfig) -> float:
    """Eq. 7: ``S_coarse^alpha * S_fine^beta * S_ICP^gamma``; negative scores clamp to 0; ``0^0 = 1``."""
    out = 1.0
    for s, e in ((s_coarse, cfg.alpha), (s_fine, cfg.beta), (s_icp, cfg.gamma)):
        out *= 1.0 if e == 0 else max(float(s), 0.0) ** float(e)
    return float(out)


def _pcd(pts: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(pts, dtype=np.float64)))


def facing_camera(R: np.ndarray, t: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,) bool: model points whose outward normal faces a camera at the origin under (R, t).

    Args: R (3, 3), t (3,) mm model -> camera; points (N, 3) model mm; normals (N, 3) model frame.
    """
    p = points @ R.T + t
    n = normals @ R.T
    return (n * p).sum(1) < 0.0


def _passthrough(target: object, candidate: object | None) -> dict:
    src = candidate if candidate is not None else getattr(target, "candidate", None)
    out = {}
    for key, names, cast, default in (
        ("obj_id", ("obj_id",), int, -1),
        ("segmenter", ("segmenter",), str, ""),
        ("mask_score", ("mask_score", "score"), float, -1.0),
        ("det_index", ("det_index",), int, -1),
        ("scene_id", ("scene_id",), int, -1),
        ("im_id", ("im_id", "image_id"), int, -1),
    ):
        val = None
        for obj in (src, target):
            if obj is None:
                continue
            for n in names:
                v = getattr(obj, n, None)
                if v is not None and (not isinstance(v, np.ndarray) or v.ndim == 0):
                    val = v
                    break
            if val is not None:
                break
        out[key] = cast(val) if val is not None else default
    return out


def refined_pose(
    coarse: CoarsePose,
    target: object,
    query: object,
    cfg: RefinementConfig,
    candidate: object | None = None,
) -> RefinedPose:
    """Refine one coarse pose with ICP and score it.

    Args:
        coarse: the matching stage's result for this candidate.
        target: TargetFeatures-like: ``sparse_points`` (n, 3) camera mm (for S_feat^fine) and
            ``dense_points`` (m, 3) camera mm (ICP target).
        query: QueryFeatures-like: ``points`` (N, 3) model mm, ``normals`` (N, 3) (optional),
            ``features``, ``diameter`` mm.
        cfg: refinement section.
        candidate: optional Candidate (obj_id, segmenter, score, det_index) to pass through;
            by default read from ``target`` (or ``target.candidate``).
    Returns:
        :class:`RefinedPose` (``valid=False`` and scores 0 if the coarse pose was invalid).
    """
    t0 = time.perf_counter()
    if cfg.score not in SCORES:
        raise ConfigError(f"refinement.score: unknown score {cfg.score!r}; expected one of {SCORES}")
    method = getattr(cfg, "icp_method", "point_to_plane")
    if method not in ICP_METHODS:
        raise ConfigError(f"refinement.icp_method: unknown method {method!r}; expected one of {ICP_METHODS}")
    p_t, _ = target_arrays(target)
    p_q, _, diameter = query_arrays(query)
    dense = np.asarray(_get(target, ("dense_points", "points_dense"), "dense target points"), dtype=np.float64)
    dense = dense.reshape(-1, 3)
    if not np.isfinite(dense).all():
        raise DataError(f"{type(target).__name__} [dense_points]: non-finite values")
    normals = getattr(query, "normals", None)
    info = _passthrough(target, candidate)
    common = dict(n_dense=len(dense), coarse_seconds=float(coarse.seconds), diameter=float(diameter),
                  score_kind=cfg.score, **info)
    if not coarse.valid:
        return RefinedPose(R=np.asarray(coarse.R, dtype=np.float64), t=np.asarray(coarse.t, dtype=np.float64),
                           s_coarse=0.0, s_fine=0.0, s_icp=0.0, s_final=0.0, s_icp_visible=0.0, icp_fitness=0.0,
                           icp_rmse=0.0, n_icp_source=0, valid=False, seconds=time.perf_counter() - t0, **common)

    hyps = [(np.asarray(coarse.R, dtype=np.float64), np.asarray(coarse.t, dtype=np.float64),
             float(coarse.s_feat), float(coarse.inlier_ratio))]
    if len(getattr(coarse, "hyp_R", ())) > 1:  # matching.n_hypotheses > 1: refine each, keep the best S_final
        hyps = [(np.asarray(R_, np.float64), np.asarray(t_, np.float64), float(f_), float(r_))
                for R_, t_, f_, r_ in zip(coarse.hyp_R, coarse.hyp_t, coarse.hyp_s_feat, coarse.hyp_inlier_ratio)]
    tgt_pcd = _pcd(dense)
    if method == "point_to_plane" and len(dense) >= MIN_ICP_POINTS:
        tgt_pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=20))
    from scipy.spatial import cKDTree

    tree = cKDTree(dense) if len(dense) else None
    args = (coarse, p_t, p_q, normals, dense, tgt_pcd, tree, diameter, method, cfg)
    full = int(cfg.icp_max_iterations)
    if len(hyps) == 1:
        best = _refine_one(*hyps[0], *args, full)
    else:  # screen every hypothesis with a short ICP, then refine the winner fully from its coarse pose
        screen = min(full, max(1, int(getattr(cfg, "icp_screen_iterations", full))))
        scored = [_refine_one(*h, *args, screen, SCREEN_SOURCE_STRIDE)["s_final"] for h in hyps]
        best = _refine_one(*hyps[int(np.argmax(scored))], *args, full)
    return RefinedPose(**best, valid=True, seconds=time.perf_counter() - t0, **common)


def _refine_one(R0, t0_, s_feat_c, ratio_c, coarse, p_t, p_q, normals, dense, tgt_pcd, tree, diameter, method, cfg,
                max_iterations, source_stride=1) -> dict:
    """ICP (``max_iterations``) from one coarse hypothesis and its scores (the RefinedPose fields that depend on it)."""
    if normals is not None and getattr(cfg, "icp_visible_only", True):
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
        src_mask = facing_camera(R0, t0_, p_q, normals)
    else:
        src_mask = np.ones(len(p_q), dtype=bool)
    src = p_q[src_mask][::source_stride]

    R, t = R0, t0_
    fitness, rmse = 0.0, 0.0
    if len(src) >= MIN_ICP_POINTS and len(dense) >= MIN_ICP_POINTS:
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R0, t0_
        if method == "point_to_plane":
            est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
        else:
            est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
        res = o3d.pipelines.registration.registration_icp(
            _pcd(src), tgt_pcd, float(cfg.icp_max_corr_rel * diameter), T0, est,
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=int(max_iterations)),
        )
        T = np.asarray(res.transformation)
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        # re-orthonormalise (ICP composes many float64 increments)
        U, _, Vt = np.linalg.svd(R)
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        fitness, rmse = float(res.fitness), float(res.inlier_rmse)

    tau_icp = float(cfg.tau_icp_rel * diameter)
    if tree is not None:
        x = p_q @ R.T + t
        # only points inside the dense cloud's bounding box grown by tau_icp can be within tau_icp of it
        near = np.all((x >= tree.mins - tau_icp) & (x <= tree.maxes + tau_icp), axis=1)
        close = np.zeros(len(p_q), dtype=bool)
        if near.any():
            d, _ = tree.query(x[near], distance_upper_bound=tau_icp)
            close[near] = d < tau_icp
    else:
        close = np.zeros(len(p_q), dtype=bool)
    s_icp = float(close.sum() / max(len(p_q), 1))
    facing_fine = facing_camera(R, t, p_q, normals) if normals is not None else np.ones(len(p_q), bool)
    s_icp_vis = float(close[facing_fine].sum() / max(int(facing_fine.sum()), 1))

    n_t = int(coarse.n_target_points)
    s_feat_fine, ratio_fine, *_ = pose_scores(R, t, p_t, p_q, coarse.corr_target_idx, coarse.corr_query_idx,
                                             coarse.corr_cos, n_t, float(coarse.tau_inlier))
    if cfg.score == "feature":
        s_c, s_f = s_feat_c, s_feat_fine
    else:
        s_c, s_f = ratio_c, ratio_fine
    return dict(R=R, t=t, s_coarse=s_c, s_fine=s_f, s_icp=s_icp, s_final=final_score(s_c, s_f, s_icp, cfg),
                s_icp_visible=s_icp_vis, icp_fitness=fitness, icp_rmse=rmse, n_icp_source=int(len(src)))
