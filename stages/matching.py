"""Feature matching: sparse-to-dense correspondences and batched triplet RANSAC.

Paper, "Our method" → Feature Matching. For every sparse target point its ``k`` nearest
query points by cosine similarity of the fused features give the correspondence set C
(Eq. 3). RANSAC samples triplets of correspondences (three *distinct* target points, one of
the ``k`` query neighbours each), prunes the triplets whose edge lengths disagree between
target and query (ratio outside ``[r, 1/r]``, ``r = cfg.edge_ratio_min``) or exceed the
object's diameter, estimates one rigid transform per surviving triplet (batched Kabsch/SVD,
reflections corrected) and scores every hypothesis over ALL correspondences:

- inliers: ``||R p_Q + t - p_T|| < tau_inlier = cfg.tau_inlier_rel * diameter`` (Eq. 4);
- ``cfg.score == "feature"``: ``S_feat`` (Eq. 5). ``cfg.s_feat_form == "best"`` (default, not the
  paper's form): ``(1/|P_T^sparse|) * sum_j max_{i: (j,i) inlier} cos(f_T^j, f_Q^i)``, each target
  point counts at most once, with its best inlier correspondence, so the score lies in [0, 1]
  like the inlier ratio (with ``k = 10`` the literal sum over inlier pairs rewards target points
  with many near-duplicate neighbours). ``"sum"`` (Eq. 5 as the paper writes it):
  ``(1/|P_T^sparse|) * sum_{(j,i) inlier} cos(f_T^j, f_Q^i)``;
- ``cfg.score == "inliers"``: the plain inlier ratio over ``P_T^sparse``, i.e. the
  fraction of target points with at least one inlier correspondence (paper ablation).

The best hypothesis wins (ties: the first sampled). Distances are evaluated as one GEMM per
chunk of hypotheses (``||R q + t - p||^2`` expanded into 17 products of per-correspondence
and per-hypothesis terms, coordinates centred so float32 is exact enough), which keeps the
whole scoring in torch on the CPU or GPU. Seeded with a ``torch.Generator``: the same seed
gives the same pose. ``device`` (``backends.device``: ``cpu``, ``cuda``, ``cuda:N``) is where the
correspondence search, the sampling, the pruning, Kabsch and the scoring run; a GPU draws other
random triplets than the CPU (its own generator), so its poses differ from the CPU's.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch

from bopbench.core.errors import ConfigError, DataError
from bopbench.core.symmetries import expand_symmetries
from bopbench.core.transforms import kabsch, kabsch_batched
from bopbench.stages.backends.device import torch_device
from bopbench.stages import feature_records as rec
from bopbench.stages.config import MatchingConfig
from bopbench.stages.threads import torch_threads

if TYPE_CHECKING:  # annotations only (the stage functions take these types)
    from bopbench.stages.query_caching import QueryFeatures
    from bopbench.stages.target_features import TargetFeatures

SCORES = ("feature", "inliers")
#: triplets whose shortest target or query edge is below this fraction of the diameter are degenerate.
MIN_EDGE_REL = 1e-3
#: triplets whose query triangle area is below this fraction of diameter^2 are (nearly) collinear.
MIN_AREA_REL = 1e-4
#: hypotheses scored per GEMM chunk (keeps the (chunk, |C|) distance block in cache).
SCORE_CHUNK = 256
#: hypotheses kept per batch for the selection of ``n_hypotheses`` distinct ones, and what "distinct" means.
POOL_PER_BATCH = 2048
HYP_DIST_REL = 0.1
HYP_ANGLE_DEG = 15.0
#: sampling step of continuous symmetries for "distinct modulo the symmetries" (x diameter, as the BOP
#: toolkit's max_sym_disc_step): 0.1 gives 32 rotations of 11.25 deg, finer than HYP_ANGLE_DEG.
HYP_SYM_STEP = 0.1
#: pool hypotheses compared with the kept ones at a time (in descending score order).
DISTINCT_CHUNK = 512


def pose_symmetries(obj) -> np.ndarray:
    """(S, 4, 4) float64 symmetry transforms of an object (identity first, t mm) for the stages.

    ``obj``: a ``datasets.types.ObjectInfo`` (models_info ``symmetries_discrete`` /
    ``symmetries_continuous``), expanded as the evaluator expands them
    (``core.symmetries.expand_symmetries``), with continuous symmetries sampled every ``HYP_SYM_STEP``.
    """
    return expand_symmetries(obj.symmetries_discrete, obj.symmetries_continuous, HYP_SYM_STEP)


def equivalent_poses(R: np.ndarray, t: np.ndarray, Rs: np.ndarray, ts: np.ndarray, symmetries: np.ndarray | None,
                     dist_mm: float, angle_deg: float) -> np.ndarray:
    """(B,) bool: poses ``(Rs[b], ts[b])`` within ``dist_mm`` and ``angle_deg`` of ``(R, t)`` composed with
    some symmetry (``R R_S, R t_S + t``: the same model surface in the camera).

    Args: R (3, 3), t (3,) mm; Rs (B, 3, 3), ts (B, 3) mm (model -> camera); symmetries (S, 4, 4) or None
    (the identity only).
    """
    S = np.eye(4)[None] if symmetries is None or len(symmetries) == 0 else np.asarray(symmetries, np.float64)
    RS = np.einsum("ij,sjk->sik", R, S[:, :3, :3])  # (S, 3, 3)
    tS = S[:, :3, 3] @ R.T + t  # (S, 3)
    # cos of the angle between Rs[b] and RS[s] = (<Rs[b], RS[s]>_F - 1) / 2, and the squared translation
    # distances, as two (B, S) matrix products (pools hold tens of thousands of hypotheses)
    cos = (Rs.reshape(-1, 9) @ RS.reshape(-1, 9).T - 1.0) / 2.0
    d2 = (ts * ts).sum(1)[:, None] + (tS * tS).sum(1)[None] - 2.0 * ts @ tS.T
    return ((d2 <= dist_mm * dist_mm) & (cos >= np.cos(np.radians(angle_deg)))).any(axis=1)


@dataclass(frozen=True, eq=False)
class CoarsePose:
    """The best RANSAC hypothesis for one candidate mask, with diagnostics.

    Attributes:
        R: (3, 3) float64 model -> camera rotation; t: (3,) float64 mm (``x_cam = R x_model + t``).
        score: the RANSAC score of the best hypothesis (``S_feat^coarse`` or the inlier ratio, per ``score_kind``).
        s_feat: ``S_feat^coarse`` (Eq. 5) of the best hypothesis; inlier_ratio: its inlier ratio over P_T^sparse.
        n_inliers: target points with at least one inlier correspondence; n_inlier_corr: inlier correspondences.
        n_target_points / n_query_points / n_correspondences: |P_T^sparse|, |P_Q|, |C|.
        iterations: triplets sampled (``ransac_iterations``, more when topped up to ``ransac_min_valid``
            valid ones, at most ``ransac_max_factor`` x ``ransac_iterations``); n_valid_hypotheses: triplets that passed
            pruning and were scored.
        seconds: wall time of the whole stage; seconds_scoring: of the hypothesis scoring only.
        valid: False for degenerate input (too few points, no valid triplet); then score = 0.
        reason: why not valid ("" when valid).
        corr_target_idx / corr_query_idx: (C,) int64 the correspondences (target point j, query point i),
            k per target point in descending cosine; corr_cos: (C,) float32 their cosine similarity.
        tau_inlier: mm; diameter: mm; seed: the RANSAC seed; score_kind: "feature" | "inliers";
            s_feat_form: ``matching.s_feat_form`` ("best" | "sum"), which refinement's S_feat^fine follows.
        hyp_R (H, 3, 3), hyp_t (H, 3), hyp_s_feat (H,), hyp_inlier_ratio (H,): with
            ``cfg.n_hypotheses = H > 1``, the H best mutually distinct hypotheses (index 0 = R, t),
            in float64 and the original frames, for refinement to choose from; empty when H = 1.
    """

    R: np.ndarray
    t: np.ndarray
    score: float
    s_feat: float
    inlier_ratio: float
    n_inliers: int
    n_inlier_corr: int
    n_target_points: int
    n_query_points: int
    n_correspondences: int
    iterations: int
    n_valid_hypotheses: int
    seconds: float
    seconds_scoring: float
    valid: bool
    reason: str
    corr_target_idx: np.ndarray = field(repr=False)
    corr_query_idx: np.ndarray = field(repr=False)
    corr_cos: np.ndarray = field(repr=False)
    tau_inlier: float = 0.0
    diameter: float = 0.0
    seed: int = 0
    score_kind: str = "feature"
    s_feat_form: str = "best"
    hyp_R: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)), repr=False)
    hyp_t: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)
    hyp_s_feat: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    hyp_inlier_ratio: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (one 0-d array per scalar field; ``feature_records``)."""
        return rec.to_arrays(self)

    @classmethod
    def from_arrays(cls, d: dict[str, np.ndarray]) -> "CoarsePose":
        """Inverse of :meth:`to_arrays` (a missing field or wrong dtype: DataError naming it)."""
        return rec.from_arrays(cls, d, "CoarsePose")

    def __eq__(self, other: object) -> bool:
        return rec.records_equal(self, other)

    __hash__ = None  # type: ignore[assignment]


# -- input access (the typed TargetFeatures / QueryFeatures, checked) ---------------------------
def target_arrays(target: TargetFeatures) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) float64 sparse target points (camera frame, mm) and (n, D) fused features."""
    pts = np.asarray(target.points, dtype=np.float64).reshape(-1, 3)
    feats = np.asarray(target.features, dtype=np.float32)
    if feats.ndim != 2 or len(feats) != len(pts):
        raise DataError(f"TargetFeatures [features]: expected ({len(pts)}, D), got {feats.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(feats).all()):
        raise DataError("TargetFeatures [points/features]: non-finite values; "
                        "target points must come from valid depth")
    return pts, feats


def query_arrays(query: QueryFeatures) -> tuple[np.ndarray, np.ndarray, float]:
    """(N, 3) float64 query points (model frame, mm), (N, D) fused features, diameter mm."""
    pts = np.asarray(query.points, dtype=np.float64).reshape(-1, 3)
    feats = np.asarray(query.features, dtype=np.float32)
    if feats.ndim != 2 or len(feats) != len(pts):
        raise DataError(f"QueryFeatures [features]: expected ({len(pts)}, D), got {feats.shape}")
    diameter = float(query.diameter)
    return pts, feats, diameter


def correspondences(f_target: torch.Tensor, f_query: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-``k`` cosine neighbours target -> query.

    Args:
        f_target: (n, D) float32; f_query: (N, D) float32 (normalised here; zero rows stay zero).
    Returns:
        idx (n, k') int64 query indices and cos (n, k') float32, descending per row, k' = min(k, N).
    """
    ft = torch.nn.functional.normalize(f_target, dim=1)
    fq = torch.nn.functional.normalize(f_query, dim=1)
    sim = ft @ fq.T
    cos, idx = torch.topk(sim, min(k, fq.shape[0]), dim=1, largest=True, sorted=True)
    return idx, cos


def weighted_halves(f: np.ndarray, visual_weight: float) -> np.ndarray:
    """(n, D) fused ``[v, g] / sqrt(2)`` descriptors (``stages.fusion``) rescaled so that the cosine of two of them
    is ``w cos(v, v') + (1 - w) cos(g, g')`` with ``w = visual_weight`` (0.5 leaves them as they are)."""
    f = np.asarray(f, np.float32)
    half = f.shape[1] // 2
    scale = np.empty(f.shape[1], np.float32)
    scale[:half], scale[half:] = np.sqrt(2.0 * visual_weight), np.sqrt(2.0 * (1.0 - visual_weight))
    return f * scale


def _distinct_triplets(n: int, b: int, gen: torch.Generator) -> torch.Tensor:
    """(b, 3) int64 triplets of distinct indices in [0, n), uniformly over ordered triplets (on ``gen``'s device)."""
    dev = gen.device
    a = torch.randint(0, n, (b,), generator=gen, device=dev)
    c1 = torch.randint(0, n - 1, (b,), generator=gen, device=dev)
    c1 = c1 + (c1 >= a).long()
    c2 = torch.randint(0, n - 2, (b,), generator=gen, device=dev)
    lo, hi = torch.minimum(a, c1), torch.maximum(a, c1)
    c2 = c2 + (c2 >= lo).long()
    c2 = c2 + (c2 >= hi).long()
    return torch.stack([a, c1, c2], dim=1)


def triplet_mask(tri_t: torch.Tensor, tri_q: torch.Tensor, diameter: float, edge_ratio_min: float) -> torch.Tensor:
    """Which triplets survive pruning.

    Args:
        tri_t: (B, 3, 3) target triangle vertices (mm); tri_q: (B, 3, 3) query triangle vertices (mm).
    Returns:
        (B,) bool: every edge ratio ``min(e_T, e_Q) / max(e_T, e_Q) >= edge_ratio_min``, no
        target or query edge longer than the diameter, none shorter than
        ``MIN_EDGE_REL * diameter``, query triangle not collinear.

    Evaluated on squared lengths, edge by edge on the survivors of the previous edge (most
    random triplets fail on the first), which gives the same mask as testing all at once.
    """
    r2 = float(edge_ratio_min) ** 2
    d2, lo2 = float(diameter) ** 2, (MIN_EDGE_REL * float(diameter)) ** 2
    ok = torch.ones(tri_t.shape[0], dtype=torch.bool, device=tri_t.device)
    idx = torch.arange(tri_t.shape[0], device=tri_t.device)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        et = ((tri_t[idx, a] - tri_t[idx, b]) ** 2).sum(1)
        eq = ((tri_q[idx, a] - tri_q[idx, b]) ** 2).sum(1)
        mn, mx = torch.minimum(et, eq), torch.maximum(et, eq)
        keep = (mn >= r2 * mx) & (mx <= d2) & (mn >= lo2)
        ok[idx[~keep]] = False
        idx = idx[keep]
        if len(idx) == 0:
            return ok
    q = tri_q[idx]
    area2 = torch.linalg.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0], dim=1).norm(dim=1)
    ok[idx[area2 < 2.0 * MIN_AREA_REL * diameter * diameter]] = False
    return ok


def surviving_triplets(ci: torch.Tensor, cand_t: torch.Tensor, cand_q: torch.Tensor, diameter: float,
                       edge_ratio_min: float) -> torch.Tensor:
    """Indices (ascending, int64) of the rows of ``ci`` that :func:`triplet_mask` keeps.

    Args:
        ci: (B, 3) int64 correspondence ids; cand_t / cand_q: (C, 3) the correspondences' target /
            query points. Same arithmetic as ``triplet_mask(cand_t[ci], cand_q[ci], ...)`` (so the
            same survivors), but the vertices are gathered edge by edge, only for the triplets that
            survived the previous edge (RANSAC's hot loop: most random triplets fail the first edge),
            one coordinate at a time (:func:`_edge2`).
    """
    r2 = float(edge_ratio_min) ** 2
    d2, lo2 = float(diameter) ** 2, (MIN_EDGE_REL * float(diameter)) ** 2
    idx = torch.arange(ci.shape[0], device=ci.device)
    cols = [ci[:, 0], ci[:, 1], ci[:, 2]]
    xyz = torch.cat([cand_t, cand_q], dim=1).T.contiguous()  # (6, C): target x, y, z, query x, y, z
    for a, b in ((0, 1), (1, 2), (2, 0)):
        et, eq = _edge2(xyz, cols[a], cols[b])
        mn, mx = torch.minimum(et, eq), torch.maximum(et, eq)
        sel = ((mn >= r2 * mx) & (mx <= d2) & (mn >= lo2)).nonzero().squeeze(1)
        idx = idx.index_select(0, sel)
        if len(idx) == 0:
            return idx
        cols = [c.index_select(0, sel) for c in cols]
    q0, q1, q2 = (cand_q.index_select(0, c) for c in cols)
    area2 = torch.linalg.cross(q1 - q0, q2 - q0, dim=1).norm(dim=1)
    return idx[area2 >= 2.0 * MIN_AREA_REL * diameter * diameter]


def _edge2(xyz: torch.Tensor, ia: torch.Tensor, ib: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) squared lengths of the target and of the query edges ``ia[b] -> ib[b]`` of (6, C) ``xyz`` (rows: the
    correspondences' target x, y, z, then query x, y, z): ``dx^2 + dy^2 + dz^2`` summed in that order, the values
    ``((p[ia] - p[ib]) ** 2).sum(1)`` gives, with two gathers of (6, B) numbers instead of four of (B, 3) rows."""
    d = xyz.index_select(1, ia) - xyz.index_select(1, ib)
    d = d * d
    return d[0] + d[1] + d[2], d[3] + d[4] + d[5]


def _corr_design(p_t: torch.Tensor, p_q: torch.Tensor) -> torch.Tensor:
    """(17, C) per-correspondence terms of ``||R q + t - p||^2`` (see :func:`_hyp_design`)."""
    outer = (p_t[:, :, None] * p_q[:, None, :]).reshape(-1, 9)  # p_a q_b, row-major (a, b)
    sq = (p_t * p_t).sum(1, keepdim=True) + (p_q * p_q).sum(1, keepdim=True)
    one = torch.ones_like(sq)
    return torch.cat([outer, p_t, p_q, one, sq], dim=1).T.contiguous()


def _hyp_design(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B, 17) per-hypothesis terms: ``[-2 R_ab, -2 t, 2 R^T t, |t|^2, 1]``."""
    rtt = torch.einsum("bji,bj->bi", R, t)
    return torch.cat(
        [-2.0 * R.reshape(-1, 9), -2.0 * t, 2.0 * rtt, (t * t).sum(1, keepdim=True), torch.ones_like(t[:, :1])], dim=1
    )


def score_hypotheses(
    R: torch.Tensor,
    t: torch.Tensor,
    design: torch.Tensor,
    corr_cos: torch.Tensor,
    n_target: int,
    k: int,
    tau: float,
    kind: str,
    form: str = "best",
) -> torch.Tensor:
    """Scores of B hypotheses over all correspondences (grouped k per target point).

    Args:
        R: (B, 3, 3), t: (B, 3) hypotheses in the centred frames; design: (17, C) from
        :func:`_corr_design`; corr_cos: (C,) cosines, C = n_target * k, descending per group.
        form: ``matching.s_feat_form``: "best" (best inlier per target point) or "sum" (every inlier pair).
    Returns:
        (B,) float32 ``S_feat`` (Eq. 5) or inlier ratio.
    """
    w = _hyp_design(R, t)
    out = torch.empty(len(w), dtype=torch.float32, device=w.device)
    tau2 = float(tau) ** 2
    for s in range(0, len(w), SCORE_CHUNK):
        inl = (w[s : s + SCORE_CHUNK] @ design) < tau2
        if kind == "feature" and form == "sum":
            out[s : s + SCORE_CHUNK] = torch.where(inl, corr_cos, 0.0).sum(dim=1) / n_target
        elif kind == "feature":
            best = torch.where(inl, corr_cos, -2.0).view(-1, n_target, k).amax(dim=2)
            out[s : s + SCORE_CHUNK] = torch.where(best > -1.5, best, 0.0).sum(dim=1) / n_target
        else:
            out[s : s + SCORE_CHUNK] = inl.view(-1, n_target, k).any(dim=2).sum(dim=1).float() / n_target
    return out


def pose_scores(
    R: np.ndarray,
    t: np.ndarray,
    p_target: np.ndarray,
    p_query: np.ndarray,
    corr_target_idx: np.ndarray,
    corr_query_idx: np.ndarray,
    corr_cos: np.ndarray,
    n_target: int,
    tau: float,
    form: str = "best",
) -> tuple[float, float, int, int]:
    """Eq. 5 and the inlier ratio of ONE pose (float64 reference, also used by refinement).

    Args:
        R (3, 3), t (3,) mm: model -> camera; p_target (n, 3) camera mm; p_query (N, 3) model mm;
        corr_*: (C,) the correspondences; n_target = |P_T^sparse|; tau mm; form: ``matching.s_feat_form``.
    Returns:
        (S_feat, inlier_ratio, n_inlier_target_points, n_inlier_correspondences).
    """
    if n_target == 0 or len(corr_target_idx) == 0:
        return 0.0, 0.0, 0, 0
    q = p_query[corr_query_idx] @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
    d = np.linalg.norm(q - p_target[corr_target_idx], axis=1)
    inl = d < tau
    best = np.full(n_target, -np.inf)
    np.maximum.at(best, corr_target_idx[inl], corr_cos[inl].astype(np.float64))
    hit = np.isfinite(best)
    s_feat = best[hit].sum() if form == "best" else corr_cos[inl].astype(np.float64).sum()
    return float(s_feat / n_target), float(hit.sum() / n_target), int(hit.sum()), int(inl.sum())


def _invalid(reason: str, n_t: int, n_q: int, cfg: MatchingConfig, diameter: float, seed: int, t0: float,
             p_target: np.ndarray, corr=None, iterations: int = 0) -> CoarsePose:
    t = p_target.mean(0) if len(p_target) else np.zeros(3)
    ci, cq, cc = corr if corr is not None else (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.float32))
    return CoarsePose(
        R=np.eye(3), t=np.asarray(t, dtype=np.float64), score=0.0, s_feat=0.0, inlier_ratio=0.0,
        n_inliers=0, n_inlier_corr=0, n_target_points=n_t, n_query_points=n_q, n_correspondences=len(ci),
        iterations=iterations, n_valid_hypotheses=0, seconds=time.perf_counter() - t0, seconds_scoring=0.0,
        valid=False, reason=reason, corr_target_idx=ci, corr_query_idx=cq, corr_cos=cc,
        tau_inlier=float(cfg.tau_inlier_rel * diameter), diameter=float(diameter), seed=int(seed), score_kind=cfg.score,
    )


def _matching_arrays(target: TargetFeatures, query: QueryFeatures) -> tuple:
    """``(p_t, f_t, p_q, f_q, diameter)`` of a candidate's target and its object's query, checked."""
    p_t, f_t = target_arrays(target)
    p_q, f_q, diameter = query_arrays(query)
    if len(p_t) and len(p_q) and f_t.shape[1] != f_q.shape[1]:
        raise DataError(f"target/query features: dimensions differ ({f_t.shape[1]} vs {f_q.shape[1]}); "
                        "both must come from the same backends and PCA basis")
    if not diameter > 0:
        raise DataError(f"query [diameter]: must be > 0 mm, got {diameter}")
    return p_t, f_t, p_q, f_q, diameter


def _correspondence_set(f_t: np.ndarray, f_q: np.ndarray, cfg: MatchingConfig, n_t: int, dev) -> tuple:
    """``(k, corr_t, corr_q, corr_c, corr_np)``: every target point's ``k`` best query points by cosine
    similarity (the halves weighted by ``cfg.visual_weight``), as tensors on ``dev`` and as numpy
    (int64 target / query indices, float32 cosines)."""
    w = float(cfg.visual_weight)
    if not 0.0 <= w <= 1.0:
        raise ConfigError(f"matching.visual_weight: must lie in [0, 1], got {w}")
    if w != 0.5:  # 0.5: the fused descriptor as it is (both halves equal, the paper)
        f_t, f_q = weighted_halves(f_t, w), weighted_halves(f_q, w)
    ft = torch.from_numpy(np.ascontiguousarray(f_t)).to(dev)
    fq = torch.from_numpy(np.ascontiguousarray(f_q)).to(dev)
    idx, cos = correspondences(ft, fq, cfg.k)
    k = idx.shape[1]
    corr_t = torch.arange(n_t, device=dev).repeat_interleave(k)
    corr_q = idx.reshape(-1)
    corr_c = cos.reshape(-1).contiguous()
    corr_np = (corr_t.cpu().numpy().astype(np.int64), corr_q.cpu().numpy().astype(np.int64),
               corr_c.cpu().numpy().astype(np.float32))
    return k, corr_t, corr_q, corr_c, corr_np


def _best_triplet(kept: list, cand_t, cand_q, design, corr_c, n_t: int, k: int, tau: float, cfg: MatchingConfig,
                  n_hyp: int, dev) -> tuple:
    """``(best triplet or None, pool, scoring seconds)`` over the surviving triplets ``kept`` (per batch).

    Kabsch and scoring once over all survivors (the sampling does not depend on the scores): the
    same per-hypothesis results as batch by batch, without the per-batch overheads. ``pool``: (scores, R,
    t, triplets) of the best POOL_PER_BATCH of each batch (centred frames), for ``n_hyp > 1``."""
    pool: list[tuple] = []
    if not kept:
        return None, pool, 0.0
    sizes = [len(c) for c in kept]
    ci_all = torch.cat(kept)
    R, t = kabsch_batched(cand_q[ci_all], cand_t[ci_all])  # (V, 3, 3) query -> target triangles
    ts = time.perf_counter()
    scores = score_hypotheses(R, t, design, corr_c, n_t, k, tau, cfg.score, cfg.s_feat_form)
    t_score = time.perf_counter() - ts
    j = int(torch.argmax(scores))  # the first maximum = the first sampled among ties
    best_tri = ci_all[j].cpu().numpy().copy()
    if n_hyp > 1:  # the best POOL_PER_BATCH of each batch, for the distinct-hypotheses selection
        for sl, sc in zip(torch.split(torch.arange(len(ci_all), device=dev), sizes), torch.split(scores, sizes)):
            top = sl[torch.topk(sc, min(len(sc), POOL_PER_BATCH)).indices]
            pool.append((scores[top].cpu().numpy().astype(np.float64), R[top].double().cpu().numpy(),
                         t[top].double().cpu().numpy(), ci_all[top].cpu().numpy()))
    return best_tri, pool, t_score


def coarse_pose(target: TargetFeatures, query: QueryFeatures, cfg: MatchingConfig, seed: int,
                symmetries: np.ndarray | None = None, device: str = "cpu") -> CoarsePose:
    """The coarse pose of one candidate: top-k matching, then batched triplet RANSAC.

    Args:
        target: the candidate's TargetFeatures (``points`` (n, 3) camera mm, ``features`` (n, D) fused).
        query: the object's QueryFeatures (``points`` (N, 3) model mm, ``features`` (N, D), ``diameter`` mm).
        cfg: matching section; seed: RANSAC seed (same seed, same pose).
        symmetries: (S, 4, 4) the object's symmetry transforms (:func:`pose_symmetries`), identity first,
            or None; with ``cfg.symmetry_aware_hypotheses`` the ``n_hypotheses`` differ modulo them.
        device: ``backends.device`` (``cpu``, ``cuda``, ``cuda:N``): where the torch work runs; a missing
            GPU is a BackendError.
    Returns:
        :class:`CoarsePose`; ``valid=False`` with a ``reason`` (never an exception) when there
        are fewer than 3 target/query points or no triplet survives pruning.
    """
    t0 = time.perf_counter()
    dev = torch_device(device)
    _check_config(cfg)
    p_t, f_t, p_q, f_q, diameter = _matching_arrays(target, query)
    n_t, n_q = len(p_t), len(p_q)
    if n_t < 3 or n_q < 3:
        return _invalid(f"too few points: {n_t} target, {n_q} query (need >= 3 each)",
                        n_t, n_q, cfg, diameter, seed, t0, p_t)

    with torch.inference_mode(), torch_threads(1):
        k, corr_t, corr_q, corr_c, corr_np = _correspondence_set(f_t, f_q, cfg, n_t, dev)

        c_t = p_t.mean(0)
        c_q = p_q.mean(0)
        pt = torch.from_numpy((p_t - c_t).astype(np.float32)).to(dev)
        pq = torch.from_numpy((p_q - c_q).astype(np.float32)).to(dev)
        cand_t = pt[corr_t]  # (C, 3)
        cand_q = pq[corr_q]
        design = _corr_design(cand_t, cand_q)
        gen = torch.Generator(device=dev).manual_seed(int(seed))
        tau = float(cfg.tau_inlier_rel * diameter)

        n_hyp = max(1, int(cfg.n_hypotheses))
        kept, n_valid, n_drawn = _sample_triplets(n_t, k, cand_t, cand_q, diameter, cfg, gen, dev)
        best_tri, pool, t_score = _best_triplet(kept, cand_t, cand_q, design, corr_c, n_t, k, tau, cfg, n_hyp, dev)

    if best_tri is None:
        return _invalid(f"no valid triplet among {n_drawn} sampled (edge ratio >= {cfg.edge_ratio_min}, "
                        f"edges <= diameter {diameter:.1f} mm)", n_t, n_q, cfg, diameter, seed, t0, p_t,
                        corr_np, int(n_drawn))

    # The winning triplet's transform again in float64, in the original (uncentred) frames.
    R64, t64 = kabsch(p_q[corr_np[1][best_tri]], p_t[corr_np[0][best_tri]])
    form = cfg.s_feat_form
    s_feat, ratio, n_in, n_in_corr = pose_scores(R64, t64, p_t, p_q, *corr_np, n_t, tau, form)
    hyp = {}
    if n_hyp > 1:
        syms = symmetries if cfg.symmetry_aware_hypotheses else None
        hyp = _distinct_hypotheses(pool, c_t, c_q, R64, t64, s_feat, ratio, n_hyp, p_t, p_q, corr_np, n_t, tau,
                                   diameter, syms, form)
    return CoarsePose(
        **hyp,
        R=R64, t=t64, score=s_feat if cfg.score == "feature" else ratio, s_feat=s_feat, inlier_ratio=ratio,
        n_inliers=n_in, n_inlier_corr=n_in_corr, n_target_points=n_t, n_query_points=n_q,
        n_correspondences=len(corr_np[0]), iterations=int(n_drawn), n_valid_hypotheses=n_valid,
        seconds=time.perf_counter() - t0, seconds_scoring=t_score, valid=True, reason="",
        corr_target_idx=corr_np[0], corr_query_idx=corr_np[1], corr_cos=corr_np[2],
        tau_inlier=tau, diameter=float(diameter), seed=int(seed), score_kind=cfg.score, s_feat_form=form,
    )


def _check_config(cfg: MatchingConfig) -> None:
    """ConfigError for a score, k or iteration count coarse_pose cannot use."""
    if cfg.score not in SCORES:
        raise ConfigError(f"matching.score: unknown score {cfg.score!r}; expected one of {SCORES}")
    if cfg.s_feat_form not in ("best", "sum"):
        raise ConfigError(f"matching.s_feat_form: unknown {cfg.s_feat_form!r}; expected best or sum")
    if cfg.k < 1 or cfg.ransac_iterations < 0:
        raise ConfigError(f"matching: k must be >= 1 and ransac_iterations >= 0, got k={cfg.k}, "
                          f"ransac_iterations={cfg.ransac_iterations}")


def _sample_triplets(n_t: int, k: int, cand_t, cand_q, diameter: float, cfg: MatchingConfig, gen, dev):
    """``(kept, n_valid, n_drawn)``: the correspondence triplets that survive the edge pruning, per
    batch, their count and how many were drawn: ``ransac_iterations`` in batches, then top-up
    batches while fewer than ``ransac_min_valid`` survived, up to ``ransac_max_factor`` x in all."""
    n_valid = 0
    remaining = int(cfg.ransac_iterations)
    min_valid = int(cfg.ransac_min_valid)
    extra = max(0, int(cfg.ransac_max_factor) - 1) * remaining
    bs = max(1, int(cfg.batch_size))
    n_drawn = 0
    kept: list[torch.Tensor] = []  # surviving correspondence triplets, per batch
    while remaining > 0 or (n_valid < min_valid and extra > 0):
        if remaining <= 0:  # top-up batch
            remaining = min(bs, extra)
            extra -= remaining
        b = min(bs, remaining)
        remaining -= b
        n_drawn += b
        tj = _distinct_triplets(n_t, b, gen)  # (b, 3) target point ids
        rk = torch.randint(0, k, (b, 3), generator=gen, device=dev)
        ci = tj * k + rk  # correspondence ids
        ok = surviving_triplets(ci, cand_t, cand_q, diameter, cfg.edge_ratio_min)  # = triplet_mask(...)
        if len(ok) == 0:
            continue
        kept.append(ci[ok])
        n_valid += len(ok)
    return kept, n_valid, n_drawn


def _distinct_hypotheses(pool, c_t, c_q, R0, t0, s0, r0, n_hyp, p_t, p_q, corr, n_t, tau, diameter,
                         symmetries=None, form: str = "best") -> dict:
    """The ``n_hyp`` best hypotheses (the winner first), pairwise distinct: more than
    ``HYP_DIST_REL`` x diameter apart in translation or ``HYP_ANGLE_DEG`` in rotation, modulo the
    object's ``symmetries`` (S, 4, 4) when given (a pose equivalent to a kept one under a listed
    symmetry is the same pose for the metrics: it would waste a slot); each re-estimated from its
    triplet in float64 and scored with :func:`pose_scores`."""
    scores = np.concatenate([p[0] for p in pool])
    Rc = np.concatenate([p[1] for p in pool])
    tc = np.concatenate([p[2] for p in pool]) + c_t - np.einsum("bij,j->bi", Rc, c_q)  # original frames
    tris = np.concatenate([p[3] for p in pool])

    def distinct_from(R, t, idx):
        return ~equivalent_poses(R, t, Rc[idx], tc[idx], symmetries, HYP_DIST_REL * diameter, HYP_ANGLE_DEG)

    # Greedy: the best-scoring hypothesis distinct from every kept one, until n_hyp are kept. Walked in
    # descending score order (stable: ties keep the first sampled), chunk by chunk, so that only the pool's
    # head is compared with the kept poses (and their symmetric variants).
    Rs, ts, sf, ir = [R0], [t0], [s0], [r0]
    order = np.argsort(-scores, kind="stable")
    for c0 in range(0, len(order), DISTINCT_CHUNK):
        if len(Rs) >= n_hyp:
            break
        idx = order[c0 : c0 + DISTINCT_CHUNK]
        ok = np.ones(len(idx), bool)
        for R_, t_ in zip(Rs, ts):
            ok &= distinct_from(R_, t_, idx)
        for i in np.flatnonzero(ok):
            if not ok[i]:  # equivalent to one kept from this chunk
                continue
            j = idx[i]
            R, t = kabsch(p_q[corr[1][tris[j]]], p_t[corr[0][tris[j]]])
            f, r, *_ = pose_scores(R, t, p_t, p_q, *corr, n_t, tau, form)
            Rs.append(R), ts.append(t), sf.append(f), ir.append(r)
            if len(Rs) >= n_hyp:
                break
            ok[i + 1 :] &= distinct_from(R, t, idx[i + 1 :])
    return dict(hyp_R=np.stack(Rs), hyp_t=np.stack(ts), hyp_s_feat=np.asarray(sf, np.float64),
                hyp_inlier_ratio=np.asarray(ir, np.float64))
