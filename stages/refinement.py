"""Pose refinement: ICP of the query cloud onto ``P_T^dense`` and the final score.

Paper, "Our method" → Pose Refinement:

- ICP (Open3D ``registration_icp``, point-to-plane by default (target normals from the 20
  nearest neighbours; point-to-point slides along smooth surfaces), point-to-point selectable:
  the ICP the paper cites, Besl & McKay 1992) aligns the query points to the dense target cloud,
  starting at the coarse pose, with the correspondence distance ``cfg.icp_max_corr_rel *
  diameter`` (default 0.05; the paper's ICP works at tau_ICP = 0.03, L529-533, L564). Choice: with
  ``cfg.icp_visible_only`` (default) only the query points whose normal faces the camera at
  the coarse pose are ICP sources (a depth map can only see those; the far side would
  otherwise be pulled onto the near surface); the paper aligns all of P_Q
  (``icp_visible_only = false``). Without normals all points are used. Every
  ``cfg.icp_source_stride``-th source is used, and ICP stops after ``icp_max_iterations`` or once
  fitness and RMSE change by less than ``icp_relative_change`` (the paper gives no stopping rule).
- ``S_ICP`` (Eq. 6) = fraction of ALL query points within ``tau_icp = cfg.tau_icp_rel *
  diameter`` of the target cloud after ICP, ``|{...}| / |P_Q|`` as in the paper. With a full
  model only the visible part can match, so ``S_ICP`` is at most about 0.5 even for a perfect
  pose; the fraction over the camera-facing points is reported as ``s_icp_visible``.
- ``S_feat^fine``: Eq. 5 at the refined pose on the coarse stage's correspondences (in the coarse
  stage's ``s_feat_form``).
- ``S_final = S_coarse^alpha * S_fine^beta * S_ICP^gamma`` with ``0^0 = 1``. ``cfg.score ==
  "inliers"`` uses the inlier ratios over ``P_T^sparse`` instead of ``S_feat`` (ablation Row 2).

FreeZeV2-Accurate additions (off by default, on in the ``freezev2-accurate`` preset):

- render-and-compare (``cfg.render_compare``): ``S_render`` (:func:`render_scores`) compares the
  frozen visual backbone's maps of the image crop and of the object rendered in colour at the
  pose, over the candidate mask; ``S_final`` gets the factor ``S_render^delta``. It needs the
  image, the intrinsics, the mask, the mesh, a renderer and the visual backend
  (:class:`AppearanceInputs`), and costs per candidate a few renders and batched forward passes: the best
  ``render_hypotheses`` screened hypotheses (the best first, then in one batch those that can still beat it:
  :func:`_rendered_finals`), SAR's kept rotations with the pose, and the final pose if not rendered yet.
- SAR (``cfg.sar``, symmetry-aware refinement as in FreeZe): after ICP, the pose rotated about
  the model's principal axes (:func:`sar_rotations`) is screened with a short ICP; rotations that
  fit the depth about as well (``S_ICP >= sar_geo_ratio x`` the pose's) are geometrically
  ambiguous and the visual evidence picks among them (``S_render`` with render-and-compare,
  else :func:`visual_agreement`); the winner is refined fully. Rotations equivalent under the
  object's listed symmetries are skipped.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import open3d as o3d

from bopbench.core.errors import ConfigError, DataError
from bopbench.stages import feature_records as rec
from bopbench.stages.config import RefinementConfig
from bopbench.core.symmetries import axis_rotation
from bopbench.stages.matching import (HYP_ANGLE_DEG, HYP_DIST_REL, CoarsePose, equivalent_poses,
                                      pose_scores, query_arrays, target_arrays)

if TYPE_CHECKING:  # annotations only (the stage functions take these types)
    from bopbench.stages.query_caching import QueryFeatures
    from bopbench.stages.segmentation_ingestion import Candidate
    from bopbench.stages.target_features import TargetFeatures

SCORES = ("feature", "inliers")
ICP_METHODS = ("point_to_point", "point_to_plane")
#: fewer ICP source or target points than this: keep the coarse pose (ICP is meaningless).
MIN_ICP_POINTS = 10
#: screening ICP runs (matching.n_hypotheses > 1) use every SCREEN_SOURCE_STRIDE-th source point.
SCREEN_SOURCE_STRIDE = 2
#: render-and-compare: a feature cell counts as inside the mask / covered by the rendering when more than
#: this fraction of its pixels is.
CELL_COVER_MIN = 0.5
#: SAR: a rotation gets its screening ICP only if, before ICP, at least this fraction as many of its camera-facing
#: points lie near the depth (2 tau_icp) as of the refined pose's.
SAR_PREGATE = 0.6
#: an upper bound of S_render (a mean of cosines of unit vectors, in [0, 1] up to float32 rounding), for skipping
#: the renders of hypotheses that cannot win.
S_RENDER_MAX = 1.0 + 1e-5


@dataclass(frozen=True, eq=False)
class AppearanceInputs:
    """What render-and-compare needs beside the point clouds (one candidate).

    Attributes:
        rgb: (H, W, 3) uint8 image; K: (3, 3) intrinsics; mask: (H, W) bool candidate mask.
        mesh: the object's ``core.mesh.Mesh`` (mm, vertex colours); mesh_key: its renderer key
            (content-addressed: the same key must mean the same mesh).
        renderer: a ``core.renderer.Renderer`` of size ``cfg.render_crop_size`` squared (the crop is
            rendered directly, with the intrinsics of the crop).
        visual: the frozen visual backend the target features were computed with.
        mask_background: black out image pixels outside the mask (as ``target.mask_background``).
    """

    rgb: np.ndarray
    K: np.ndarray
    mask: np.ndarray
    mesh: object
    mesh_key: str
    renderer: object
    visual: object
    mask_background: bool = True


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
        s_render: ``S_render`` at the pose (1.0 when render-and-compare is off); n_renders: poses rendered
            for this candidate; sar_rotated: SAR replaced the refined pose by one of its rotations;
            hyp_index: which of the coarse stage's hypotheses was refined (0 = the RANSAC winner).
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
    s_render: float = 1.0
    n_renders: int = 0
    sar_rotated: bool = False
    hyp_index: int = 0

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (one 0-d array per scalar field; ``feature_records``)."""
        return rec.to_arrays(self)

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "RefinedPose":
        """Inverse of :meth:`to_arrays` (a missing field or wrong dtype: DataError naming it)."""
        return rec.from_arrays(cls, d, "RefinedPose")

    def __eq__(self, other: object) -> bool:
        return rec.records_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


def final_score(s_coarse: float, s_fine: float, s_icp: float, cfg: RefinementConfig, s_render: float = 1.0) -> float:
    """Eq. 7: ``S_coarse^alpha * S_fine^beta * S_ICP^gamma`` (times ``S_render^delta`` with render-and-compare);
    negative scores clamp to 0; ``0^0 = 1``."""
    out = 1.0
    delta = cfg.delta if cfg.render_compare else 0.0
    for s, e in ((s_coarse, cfg.alpha), (s_fine, cfg.beta), (s_icp, cfg.gamma), (s_render, delta)):
        out *= 1.0 if e == 0 else max(float(s), 0.0) ** float(e)
    return float(out)


def _pcd(pts: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(pts, dtype=np.float64)))


def facing_camera(R: np.ndarray, t: np.ndarray, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(N,) bool: model points whose outward normal faces a camera at the origin under (R, t).

    Args: R (3, 3), t (3,) mm model -> camera; points (N, 3) model mm; normals (N, 3) model frame.
    """
    return facing_camera_at(points @ R.T + t, normals, R)


def facing_camera_at(points_cam: np.ndarray, normals: np.ndarray, R: np.ndarray) -> np.ndarray:
    """:func:`facing_camera` of points already in the camera frame (``points @ R.T + t``), (N,) bool."""
    return ((normals @ R.T) * points_cam).sum(1) < 0.0


def _provenance(target: TargetFeatures, candidate: Candidate | None) -> dict:
    """The RefinedPose fields passed through from the candidate (or, without one, the target's obj_id)."""
    if candidate is None:
        return {"obj_id": int(target.obj_id)}
    return {"obj_id": int(candidate.obj_id), "segmenter": str(candidate.segmenter),
            "mask_score": float(candidate.score), "det_index": int(candidate.det_index)}


def _check_inputs(cfg: RefinementConfig, appearance) -> None:
    """ConfigError for a score or ICP method refined_pose does not know, or render-and-compare without its inputs."""
    if cfg.score not in SCORES:
        raise ConfigError(f"refinement.score: unknown score {cfg.score!r}; expected one of {SCORES}")
    if cfg.icp_method not in ICP_METHODS:
        raise ConfigError(f"refinement.icp_method: unknown method {cfg.icp_method!r}; expected one of {ICP_METHODS}")
    if cfg.render_compare and appearance is None:
        raise ConfigError("refinement.render_compare = true needs the image, mask, mesh, renderer and visual backend "
                          "(refined_pose(..., appearance=AppearanceInputs(...))); set it false to score without them")


def _hypotheses(coarse: CoarsePose) -> list[tuple]:
    """``[(R, t, s_feat, inlier_ratio)]`` to refine: the coarse pose, or each of its hypotheses
    (``matching.n_hypotheses > 1``: refine each, keep the best S_final)."""
    if len(getattr(coarse, "hyp_R", ())) > 1:
        return [(np.asarray(R_, np.float64), np.asarray(t_, np.float64), float(f_), float(r_))
                for R_, t_, f_, r_ in zip(coarse.hyp_R, coarse.hyp_t, coarse.hyp_s_feat, coarse.hyp_inlier_ratio)]
    return [(np.asarray(coarse.R, dtype=np.float64), np.asarray(coarse.t, dtype=np.float64),
             float(coarse.s_feat), float(coarse.inlier_ratio))]


def refined_pose(
    coarse: CoarsePose,
    target: TargetFeatures,
    query: QueryFeatures,
    cfg: RefinementConfig,
    candidate: object | None = None,
    *,
    symmetries: np.ndarray | None = None,
    appearance: AppearanceInputs | None = None,
) -> RefinedPose:
    """Refine one coarse pose with ICP and score it.

    Args:
        coarse: the matching stage's result for this candidate.
        target: the candidate's TargetFeatures: ``points`` (n, 3) camera mm (sparse, for S_feat^fine)
            and ``dense_points`` (m, 3) camera mm (ICP target).
        query: the object's QueryFeatures: ``points`` (N, 3) model mm, ``normals`` (N, 3),
            ``features``, ``diameter`` mm.
        cfg: refinement section.
        candidate: the Candidate (obj_id, segmenter, score, det_index) to pass through; None: only
            ``target.obj_id``.
        symmetries: (S, 4, 4) the object's symmetry transforms (``matching.pose_symmetries``) for SAR, or None.
        appearance: required when ``cfg.render_compare`` (image, mask, mesh, renderer, visual backend).
    Returns:
        :class:`RefinedPose` (``valid=False`` and scores 0 if the coarse pose was invalid).
    """
    t0 = time.perf_counter()
    _check_inputs(cfg, appearance)
    method = cfg.icp_method
    p_t, f_t = target_arrays(target)
    p_q, f_q, diameter = query_arrays(query)
    dense = np.asarray(target.dense_points, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(dense).all():
        raise DataError("TargetFeatures [dense_points]: non-finite values")
    normals = query.normals
    info = _provenance(target, candidate)
    common = dict(n_dense=len(dense), coarse_seconds=float(coarse.seconds), diameter=float(diameter),
                  score_kind=cfg.score, **info)
    if not coarse.valid:
        return RefinedPose(R=np.asarray(coarse.R, dtype=np.float64), t=np.asarray(coarse.t, dtype=np.float64),
                           s_coarse=0.0, s_fine=0.0, s_icp=0.0, s_final=0.0, s_icp_visible=0.0, icp_fitness=0.0,
                           icp_rmse=0.0, n_icp_source=0, valid=False, seconds=time.perf_counter() - t0, **common)

    hyps = _hypotheses(coarse)
    tgt_pcd = _pcd(dense)
    if method == "point_to_plane" and len(dense) >= MIN_ICP_POINTS:
        tgt_pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=20))
    from scipy.spatial import cKDTree

    tree = cKDTree(dense) if len(dense) else None
    if normals is not None:  # once per candidate, not per ICP run (the same float64 values every use would make)
        normals = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    args = (coarse, p_t, p_q, normals, dense, tgt_pcd, tree, diameter, method, cfg)
    full = int(cfg.icp_max_iterations)
    screen = min(full, max(1, int(cfg.icp_screen_iterations)))
    render = _Renders(appearance, target.box, cfg) if cfg.render_compare else None
    pick = 0
    if len(hyps) == 1:
        best, start = _refine_one(*hyps[0], *args, full), hyps[0]
    else:  # screen every hypothesis with a short ICP, then refine the winner fully from its coarse pose
        scored = [_refine_one(*h, *args, screen, SCREEN_SOURCE_STRIDE) for h in hyps]
        finals = np.array([r["s_final"] for r in scored])
        if render is not None:  # the best few screened poses, rendered and compared
            finals = _rendered_finals(scored, finals, render, cfg)
        pick = int(np.argmax(finals))
        start = hyps[pick]
        best = _refine_one(*start, *args, full)
    sar_rotated, s_ren = False, None
    if cfg.sar:
        best, sar_rotated, s_ren = _symmetry_aware(best, start, args, screen, full, p_t, f_t, f_q, query, symmetries,
                                                   render, coarse)
    if render is not None:  # SAR rendered the pose already when it kept it
        best = _with_render(best, render.scores([(best["R"], best["t"])])[0] if s_ren is None else s_ren, cfg)
    extra = dict(n_renders=render.n if render is not None else 0, sar_rotated=sar_rotated, hyp_index=pick)
    return RefinedPose(**best, **extra, valid=True, seconds=time.perf_counter() - t0, **common)


def refinement_inputs(cfg, candidate, obj, image, mesh, mesh_key: str, visual) -> dict:
    """The keyword inputs of :func:`refined_pose` that SAR and render-and-compare need, from what a caller has.

    Args:
        cfg: the whole ``MethodConfig`` (its refinement section decides what is needed; render-and-compare
            also follows ``target.mask_background``).
        candidate: the ``Candidate`` (its ``mask_rle``); obj: its ``ObjectInfo`` (symmetries) or None;
        image: ``(rgb (H, W, 3) uint8, K (3, 3))`` or None; mesh: the object's ``Mesh`` or None; mesh_key: the
        mesh's content key for the renderer; visual: a callable returning the visual backend (built lazily).
    Returns:
        ``{"symmetries": ..., "appearance": ...}`` (only what the configuration uses).
    """
    from bopbench.stages.matching import pose_symmetries

    r = cfg.refinement
    kw = {}
    if r.sar and obj is not None:
        kw["symmetries"] = pose_symmetries(obj)
    if r.render_compare:
        if image is None or mesh is None or candidate is None:
            raise ConfigError("refinement.render_compare = true: the refinement needs the image, the candidate's "
                              "mask and the object's mesh (pass image=(rgb, K), candidate, mesh)")
        from bopbench.core.renderer import get_renderer
        from bopbench.core.rle import rle_to_mask

        rgb, K = image
        size = int(r.render_crop_size)
        renderer = get_renderer(size, size, bool(r.render_msaa))
        kw["appearance"] = AppearanceInputs(rgb=np.asarray(rgb), K=np.asarray(K, np.float64),
                                            mask=rle_to_mask(candidate.mask_rle).astype(bool), mesh=mesh,
                                            mesh_key=str(mesh_key), renderer=renderer,
                                            visual=visual(), mask_background=bool(cfg.target.mask_background))
    return kw


def _with_render(res: dict, s_render: float, cfg: RefinementConfig) -> dict:
    """``res`` (a :func:`_refine_one` result) with ``s_render`` and the S_final that includes it."""
    out = dict(res, s_render=float(s_render))
    out["s_final"] = final_score(out["s_coarse"], out["s_fine"], out["s_icp"], cfg, out["s_render"])
    return out


def _rendered_finals(scored: list, finals: np.ndarray, render: "_Renders", cfg: RefinementConfig) -> np.ndarray:
    """The screened hypotheses' S_final with S_render for the ``render_hypotheses`` best (by S_final), -1 for the rest.

    The best is rendered first, then in one batch every other of the best few that can still beat it: with
    ``delta >= 0``, ``S_render^delta <= 1`` (up to :data:`S_RENDER_MAX`), so a hypothesis whose S_final without
    S_render is below the best rendered S_final cannot win the argmax; it is not rendered and gets -1, as the
    hypotheses outside the best few (the argmax, and so the pose, is the one of rendering them all).

    Args: scored: :func:`_refine_one` results; finals (G,) their S_final without S_render.
    Returns: (G,) float64.
    """
    top = np.argsort(-finals, kind="stable")[: max(1, int(cfg.render_hypotheses))]
    out = np.full(len(finals), -1.0)

    def render_(idx):
        out[idx] = [_with_render(scored[i], sr, cfg)["s_final"]
                    for i, sr in zip(idx, render.scores([(scored[i]["R"], scored[i]["t"]) for i in idx]))]

    render_(top[:1])
    rest = top[1:]
    if cfg.delta >= 0:  # (delta < 0: no bound, all are rendered)
        rest = rest[finals[rest] * S_RENDER_MAX ** float(cfg.delta) >= out[top[0]]]
    if len(rest):
        render_(rest)
    return out


def sar_rotations(points: np.ndarray, angles_deg) -> tuple[np.ndarray, np.ndarray]:
    """SAR's candidate model rotations: about each principal axis of ``points`` through their centroid.

    Args: points (N, 3) model mm (P_Q); angles_deg: the angles (e.g. 90, 180, 270).
    Returns: A (G, 3, 3), b (G, 3) mm with ``x' = A x + b`` (G = 3 x len(angles)); a pose (R, t)
        becomes ``(R A, R b + t)``.
    """
    c = points.mean(0)
    _, _, Vt = np.linalg.svd(points - c, full_matrices=False)
    A = np.array([axis_rotation(np.radians(float(a)), ax) for ax in Vt for a in angles_deg]).reshape(-1, 3, 3)
    return A, c[None] - np.einsum("gij,j->gi", A, c)


def visual_agreement(R: np.ndarray, t: np.ndarray, p_target: np.ndarray, f_target: np.ndarray, p_query: np.ndarray,
                     f_query: np.ndarray, tau: float) -> float:
    """Mean over P_T^sparse of the cosine of the VISUAL halves of the fused descriptors of each target point and
    its nearest query point at pose (R, t), 0 when that point is farther than ``tau`` mm (or the cosine < 0).

    Args: R (3, 3), t (3,) mm model -> camera; p_target (n, 3) camera mm, f_target (n, D); p_query (N, 3)
    model mm, f_query (N, D), fused ``[v, g] / sqrt(2)`` (``stages.fusion``: the first D / 2 dims are visual).
    """
    from scipy.spatial import cKDTree

    if len(p_target) == 0 or len(p_query) == 0:
        return 0.0
    half = f_target.shape[1] // 2
    d, j = cKDTree(p_query @ R.T + t).query(p_target)
    cos = 2.0 * np.einsum("ij,ij->i", f_target[:, :half], f_query[j, :half])  # each half has norm 1/sqrt(2)
    return float(np.where(d < tau, np.maximum(cos, 0.0), 0.0).mean())


def _symmetry_aware(best, start, args, screen, full, p_t, f_t, f_q, query, symmetries, render, coarse):
    """SAR: the refined pose ``best`` or, if the visual evidence prefers one, a geometrically equivalent rotation
    of it (refined fully). Returns (result dict, rotated?, S_render of the returned pose if rendered, else None)."""
    cfg, p_q, diameter = args[-1], args[2], args[7]
    A, b = sar_rotations(p_q, cfg.sar_angles_deg)
    R, t = best["R"], best["t"]
    Rg, tg = np.einsum("ij,gjk->gik", R, A), b @ R.T + t
    # rotations the metrics cannot tell apart from the pose (listed symmetries) are no alternative
    same = np.array([equivalent_poses(Rg[g], tg[g], R[None], t[None], symmetries, HYP_DIST_REL * diameter,
                                      HYP_ANGLE_DEG)[0] for g in range(len(Rg))], bool)
    # cheap pre-gate before any ICP: the rotated pose's camera-facing points near the depth (within 2 tau_icp)
    # must be at least SAR_PREGATE x as many as the refined pose's (a rotation that does not nearly fit
    # already is no geometric ambiguity)
    tree, normals, tau2 = args[6], args[3], 2.0 * float(cfg.tau_icp_rel * diameter)
    near0 = _near_fraction(R, t, p_q, normals, tree, tau2)
    keep = []
    for g in np.flatnonzero(~same):
        if _near_fraction(Rg[g], tg[g], p_q, normals, tree, tau2) < SAR_PREGATE * near0:
            continue
        r = _refine_one(Rg[g], tg[g], *start[2:], *args, screen, SCREEN_SOURCE_STRIDE)
        if r["s_icp"] >= cfg.sar_geo_ratio * best["s_icp"]:
            keep.append((g, r))
    if not keep:
        return best, False, None
    poses = [(R, t)] + [(r["R"], r["t"]) for _, r in keep]
    if render is not None:
        vis = render.scores(poses)
    else:
        tau = float(coarse.tau_inlier)
        vis = [visual_agreement(R_, t_, p_t, f_t, p_q, f_q, tau) for R_, t_ in poses]
    w = int(np.argmax(vis))
    if w == 0 or vis[w] < vis[0] + float(cfg.sar_margin):  # a rotation must win clearly, not by noise
        return best, False, (vis[0] if render is not None else None)
    g = keep[w - 1][0]
    return _refine_one(Rg[g], tg[g], *start[2:], *args, full), True, None


def render_scores(poses: list, appearance: AppearanceInputs, box, cfg: RefinementConfig) -> list[float]:
    """``S_render`` of each pose ``(R (3, 3), t (3,) mm)`` of one candidate.

    The image crop (the square ``box`` = (x0, y0, side) px of the target features, background outside the
    mask blacked out) and the object rendered in colour at each pose into the same crop (``render_crop_size``
    px, black background, as the query's views) go through the frozen visual backbone in one batch. Per pose:
    mean over the feature cells inside the mask of ``max(cos, 0)`` of the two maps where the rendering covers
    the cell, 0 where it does not (a pose that leaves part of the mask uncovered loses that part). In [0, 1].
    """
    return _Renders(appearance, box, cfg).scores(poses)


def _near_fraction(R, t, p_q, normals, tree, tau: float) -> float:
    """Fraction of the camera-facing query points at pose (R, t) within ``tau`` mm of the dense target cloud."""
    if tree is None:
        return 0.0
    m = facing_camera(R, t, p_q, normals) if normals is not None else np.ones(len(p_q), bool)
    if not m.any():
        return 0.0
    d, _ = tree.query(p_q[m][::SCREEN_SOURCE_STRIDE] @ R.T + t, distance_upper_bound=tau)
    return float(np.mean(d < tau))


class _Renders:
    """Render-and-compare for one candidate: the image crop's feature map once, renders on demand."""

    def __init__(self, app: AppearanceInputs, box, cfg: RefinementConfig):
        from bopbench.stages.target_features import crop_square

        self.app, self.size, self.n = app, int(cfg.render_crop_size), 0
        self.box = tuple(int(v) for v in np.asarray(box).reshape(3))
        mask = np.asarray(app.mask, bool)
        img = app.rgb * mask[..., None] if app.mask_background else app.rgb
        self.crop = crop_square(np.ascontiguousarray(img), self.box, self.size)
        self.mask_crop = crop_square(mask.astype(np.float32), self.box, self.size)
        self.K = crop_intrinsics(app.K, self.box, self.size)
        if not app.renderer.has_mesh(app.mesh_key):
            app.renderer.add_mesh(app.mesh_key, app.mesh)
        self.f_img = None

    def scores(self, poses) -> list[float]:
        """``S_render`` of each (R, t), one forward pass of the backbone over the rendered crops (and the image crop
        the first time)."""
        from bopbench.stages.threads import torch_threads

        crops, covers = [], []
        for R, t in poses:
            out = self.app.renderer.render([(self.app.mesh_key, R, t)], self.K, color=True, depth=True)
            crops.append(out.color)
            covers.append((out.depth > 0).astype(np.float32))
        self.n += len(poses)
        batch = np.stack(crops if self.f_img is not None else [self.crop] + crops)
        with torch_threads(1):
            fm = self.app.visual.dense_features(np.ascontiguousarray(batch))
        fm = fm / fm.norm(dim=1, keepdim=True).clamp_min(1e-12)
        if self.f_img is None:
            self.f_img, fm = fm[:1], fm[1:]
        cos = (fm * self.f_img).sum(1).numpy()  # (P, h, w)
        h, w = cos.shape[1:]
        inside = _cells(self.mask_crop, h, w) > CELL_COVER_MIN
        n_in = max(int(inside.sum()), 1)
        return [float((np.maximum(c, 0.0) * (inside & (_cells(cv, h, w) > CELL_COVER_MIN))).sum() / n_in)
                for c, cv in zip(cos, covers)]


def _cells(img: np.ndarray, h: int, w: int) -> np.ndarray:
    """(S, S) float image -> (h, w) mean over each feature cell (S divisible by h, w: the backbone's stride)."""
    S = img.shape[0]
    if S % h or S % w:
        import cv2

        return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return img.reshape(h, S // h, w, S // w).mean(axis=(1, 3))


def crop_intrinsics(K: np.ndarray, box: tuple[int, int, int], size: int) -> np.ndarray:
    """(3, 3) intrinsics that render the square ``box`` = (x0, y0, side) px of an image with ``K`` directly at
    ``size`` x ``size`` px (the same pixel mapping as ``target_features.image_to_crop``)."""
    x0, y0, side = box
    s = size / float(side)
    K = np.asarray(K, np.float64)
    return np.array([[K[0, 0] * s, K[0, 1] * s, (K[0, 2] - x0 + 0.5) * s - 0.5],
                     [0.0, K[1, 1] * s, (K[1, 2] - y0 + 0.5) * s - 0.5],
                     [0.0, 0.0, 1.0]])


def _refine_one(R0, t0_, s_feat_c, ratio_c, coarse, p_t, p_q, normals, dense, tgt_pcd, tree, diameter, method, cfg,
                max_iterations, source_stride=1) -> dict:
    """ICP (``max_iterations``) from one coarse hypothesis and its scores (the RefinedPose fields that depend on it)."""
    if normals is not None and cfg.icp_visible_only:
        src_mask = facing_camera(R0, t0_, p_q, normals)
    else:
        src_mask = np.ones(len(p_q), dtype=bool)
    src = p_q[src_mask][:: source_stride * int(cfg.icp_source_stride)]

    R, t = R0, t0_
    fitness, rmse = 0.0, 0.0
    if len(src) >= MIN_ICP_POINTS and len(dense) >= MIN_ICP_POINTS:
        T0 = np.eye(4)
        T0[:3, :3], T0[:3, 3] = R0, t0_
        if method == "point_to_plane":
            est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
        else:
            est = o3d.pipelines.registration.TransformationEstimationPointToPoint()
        tol = float(cfg.icp_relative_change)
        res = o3d.pipelines.registration.registration_icp(
            _pcd(src), tgt_pcd, float(cfg.icp_max_corr_rel * diameter), T0, est,
            o3d.pipelines.registration.ICPConvergenceCriteria(relative_fitness=tol, relative_rmse=tol,
                                                              max_iteration=int(max_iterations)),
        )
        T = np.asarray(res.transformation)
        R, t = T[:3, :3].copy(), T[:3, 3].copy()
        # re-orthonormalise (ICP composes many float64 increments)
        U, _, Vt = np.linalg.svd(R)
        R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
        fitness, rmse = float(res.fitness), float(res.inlier_rmse)

    tau_icp = float(cfg.tau_icp_rel * diameter)
    x = p_q @ R.T + t  # P_Q in the camera frame at the refined pose
    if tree is not None:
        # only points inside the dense cloud's bounding box grown by tau_icp can be within tau_icp of it
        near = np.all((x >= tree.mins - tau_icp) & (x <= tree.maxes + tau_icp), axis=1)
        close = np.zeros(len(p_q), dtype=bool)
        if near.any():
            d, _ = tree.query(x[near], distance_upper_bound=tau_icp)
            close[near] = d < tau_icp
    else:
        close = np.zeros(len(p_q), dtype=bool)
    s_icp = float(close.sum() / max(len(p_q), 1))
    facing_fine = facing_camera_at(x, normals, R) if normals is not None else np.ones(len(p_q), bool)
    s_icp_vis = float(close[facing_fine].sum() / max(int(facing_fine.sum()), 1))

    n_t = int(coarse.n_target_points)
    s_feat_fine, ratio_fine, *_ = pose_scores(R, t, p_t, p_q, coarse.corr_target_idx, coarse.corr_query_idx,
                                             coarse.corr_cos, n_t, float(coarse.tau_inlier),
                                             str(getattr(coarse, "s_feat_form", "best")))
    if cfg.score == "feature":
        s_c, s_f = s_feat_c, s_feat_fine
    else:
        s_c, s_f = ratio_c, ratio_fine
    return dict(R=R, t=t, s_coarse=s_c, s_fine=s_f, s_icp=s_icp, s_final=final_score(s_c, s_f, s_icp, cfg),
                s_icp_visible=s_icp_vis, icp_fitness=fitness, icp_rmse=rmse, n_icp_source=int(len(src)))
