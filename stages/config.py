"""Frozen, typed hyper-parameters of the FreeZeV2 stages.

Defaults are the ``freezev2`` preset's: the paper's hyper-parameters ("Experimental setup") with the
offline default backends (XFeat for vision, FPFH for geometry) and the deviations that help those
backends. The paper's own value of every field (or that the paper is silent on it) is recorded in
``bopbench.pipelines.paper_recipe`` and applied by the ``freezev2-paper`` preset; docs/deviations.md
names, justifies and measures each difference. Each stage reads only its own section; the pipeline
hashes exactly that section (plus the backend names it uses) into the stage's cache key.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from bopbench.core.errors import ConfigError

# Photometric normalisation of the object pixels the visual backbone sees (stages/photometric.py):
# "none" (the paper) | "standardize" (per-channel mean/std inside the mask) | "equalize" (per-channel
# histogram equalisation inside the mask). query.photometric and target.photometric must be equal.
Photometric = Literal["none", "standardize", "equalize"]


@dataclass(frozen=True)
class IngestionConfig:
    """Segmentation ingestion: which candidate masks each segmenter contributes."""

    # localization: M = N + extra_masks ("n_plus"), or M = masks_factor * N ("times").
    m_rule: Literal["n_plus", "times"] = "n_plus"
    extra_masks: int = 1  # M = N + 1 (paper)
    masks_factor: int = 2  # used when m_rule == "times" (M = 2N)
    detection_max_masks: int = 100  # M in 6D detection
    tau_mask: float = 0.4  # detection: drop masks scored below this


@dataclass(frozen=True)
class QueryConfig:
    """Query caching (offline, once per object)."""

    n_points_raw: int = 8000  # Poisson-disk samples before the visibility filter
    n_points: int = 5000  # target size of P_Q after filtering (subsampled if above)
    icosphere_subdivisions: int = 2  # 162 viewpoints
    image_size: int = 480
    object_fill: float = 0.5  # object spans ~50 % of the image
    min_views: int = 18  # V
    visibility_tol_rel: float = 0.01  # |z_point - z_rendered| < tol * diameter => visible
    view_weight: Literal["cosine", "uniform"] = "cosine"  # "cosine" (|n . view dir|) or "uniform"
    geo_scales: tuple = (0.3, 0.4)  # neighbourhood radii, fraction of the diameter
    geo_dim: int = 32  # per scale; fused dim = 2 * len(geo_scales) * geo_dim
    # true: each scale's geometric descriptor is mapped to geo_dim by a PCA fitted on the query (FPFH's 33 -> 32
    # needs it); false (the paper's Eq. 1-2: only the visual features are reduced): the backend's descriptor as
    # it is, which needs the backend's dimension to equal geo_dim (GeDi: 32)
    geo_pca: bool = True
    n_views_batch: int = 18  # views per backbone forward pass
    crop_size: int = 224  # each view's object crop (square box around the rendered mask) is resized to this
    geo_voxel_rel: float = 0.04  # geometric support cloud voxel size, x diameter (targets reuse it)
    normal_radius_rel: float = 0.1  # normal estimation radius for geometric descriptors, x diameter
    # "views": each point's geometric descriptor is the weighted mean over the rendered views of the
    # descriptor computed on that view's visible surface only (as a target sees it; FPFH is not robust
    # to the missing far side); "model": one descriptor on the whole-model cloud (as the paper does with GeDi)
    geo_source: Literal["views", "model"] = "views"
    # 1 (paper) | 2 | 4: average each view's visual map over 90-degree rotations of the crop (must equal
    # target.vis_rotations). 4 (default): XFeat descriptors are not rotation invariant, and the views'
    # fixed "up" rarely matches a target's in-plane rotation (DINOv2 is more tolerant)
    vis_rotations: Literal[1, 2, 4] = 4
    # normalisation of each view's object pixels before the visual backbone (must equal target.photometric)
    photometric: Photometric = "none"


@dataclass(frozen=True)
class TargetConfig:
    """Target features (online, per candidate mask)."""

    mode: Literal["sparse", "dense"] = "sparse"  # 16x16 grid (paper) | every masked pixel (FreeZe-style)
    grid_size: int = 16
    n_dense_points: int = 3000  # P_T^dense
    dense_max_points: int = 3000  # cap for the "dense" baseline's feature points
    crop_size: int = 224  # crop resized to this for the visual backbone
    # drop masked depth farther than this * diameter from the median; 0: keep all of it (the paper has no filter)
    depth_outlier_rel: float = 1.0
    # support cloud of the geometric descriptors: "voxel" = all masked depth voxelised at the query's voxel size
    # (query.geo_voxel_rel, the density of the query's support); "dense" (the paper, L478-479) = P_T^dense
    geo_support: Literal["voxel", "dense"] = "voxel"
    mask_background: bool = True  # black out crop pixels outside the mask (query renders have a black background)
    min_points: int = 3  # fewer feature points than this -> EmptyTargetError
    # average the crop's visual map over this many 90-degree rotations (must equal query.vis_rotations); 1: one
    # plain pass (the paper)
    vis_rotations: Literal[1, 2, 4] = 4
    photometric: Photometric = "none"  # normalisation of the masked crop's object pixels (= query.photometric)


@dataclass(frozen=True)
class MatchingConfig:
    """Correspondences and RANSAC."""

    k: int = 10
    ransac_iterations: int = 10000  # triplets sampled (paper)
    # top-up: while fewer than ransac_min_valid triplets have passed the pruning, keep sampling batches,
    # up to ransac_max_factor x ransac_iterations triplets in all (ransac_min_valid = 0: the paper's fixed
    # budget). With weak features (XFeat + FPFH on texture-less parts) < 1 % of the triplets survive the pruning.
    # max_factor 15 (was 30): equal accuracy (tiny 25/23/24 of 26 at seeds 0/1/2 either way; default preset
    # 0.919 vs 0.912 MSSD < 0.1 d), half the worst-case draws; 10 drops tiny to 23/26
    ransac_min_valid: int = 3000
    ransac_max_factor: int = 15
    tau_inlier_rel: float = 0.03  # x diameter
    edge_ratio_min: float = 0.9  # triplet pruning: query/target edge length ratio within [r, 1/r]
    score: Literal["feature", "inliers"] = "feature"  # S_feat (Eq. 5) | plain inlier ratio
    # S_feat's sum (Eq. 5): "best" = each target point counts once, with its best inlier correspondence (in
    # [0, 1] like the inlier ratio); "sum" (the paper's Eq. 5 as written) = the sum over all inlier pairs (j, i),
    # / |P_T^sparse| (with k = 10 a target point with several inlier neighbours counts several times)
    s_feat_form: Literal["best", "sum"] = "best"
    batch_size: int = 10000
    # hypotheses passed to refinement: 1 = the paper (the best one, L521 and L525); H > 1 (default 3; 5 gave the
    # same accuracy: tiny 72 vs 72 hits over seeds 0-2, default preset 0.919 both, at 2 more screening ICPs) = the
    # H best mutually distinct hypotheses are each refined and the best S_final kept (helps texture-less objects
    # whose wrong "flipped" poses can out-score the right one on ambiguous correspondences)
    n_hypotheses: int = 3
    # with n_hypotheses > 1: "distinct" is judged modulo the object's symmetries (models_info.json, expanded as
    # the evaluator does, continuous ones every 0.1 rad): a pose equivalent to a kept one under a listed symmetry
    # does not take a slot. False: the plain pose distance (symmetric objects may spend slots on equivalent poses)
    symmetry_aware_hypotheses: bool = True
    # weight of the visual half of the fused descriptor in the correspondence cosine (and so in S_feat):
    # cos = w cos_vis + (1 - w) cos_geo. 0.5 = the fused descriptor as the paper builds it (equal halves)
    visual_weight: float = 0.5


@dataclass(frozen=True)
class RefinementConfig:
    """ICP refinement and final score."""

    icp_max_iterations: int = 30
    # with matching.n_hypotheses > 1: each hypothesis is screened with this many ICP iterations (on every
    # 2nd source point), and the best (by S_final) is refined again from its coarse pose with icp_max_iterations
    icp_screen_iterations: int = 5
    icp_max_corr_rel: float = 0.05  # ICP correspondence distance, x diameter (the paper: tau_ICP = 0.03)
    # ICP cost (before: icp_relative_change = 1e-6, Open3D's default, and icp_source_stride = 1; the paper
    # gives no convergence test). ICP stops before icp_max_iterations (or icp_screen_iterations) once both its
    # fitness and its inlier RMSE change by less than icp_relative_change from one iteration to the next (Open3D's
    # ICPConvergenceCriteria relative_fitness = relative_rmse); its sources are every icp_source_stride-th
    # camera-facing query point (screening runs take every 2nd of those). 1e-4 and 2: ~40 % less refinement time at
    # equal accuracy (synth default, 20 images, seeds 0/1/2: MSSD < 0.1 d 0.885/0.919/0.905 either way, AR_MSSD
    # 0.859/0.885/0.874 -> 0.865/0.890/0.874; lmo-semireal sam: AR 0.654/0.651/0.644 -> 0.647/0.647/0.646, seed spread
    # 0.010; 1e-4 alone: lmo AR 0.654 = that of 1e-6 with stride 1)
    icp_relative_change: float = 1e-4
    icp_source_stride: int = 2
    tau_icp_rel: float = 0.03  # S_ICP threshold, x diameter
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 1.0
    score: Literal["feature", "inliers"] = "feature"  # S_feat | inlier ratios instead of S_feat
    # "point_to_plane": target normals from 20-NN; "point_to_point": the ICP the paper cites (Besl & McKay 1992)
    icp_method: Literal["point_to_plane", "point_to_point"] = "point_to_plane"
    # ICP sources: only query points facing the camera at the coarse pose; false: all of P_Q (the paper, L529)
    icp_visible_only: bool = True
    # SAR, symmetry-aware refinement (FreeZe, Caraffa et al. 2024): the refined pose is rotated about the model's
    # principal axes (through the centroid of P_Q; our choice of axes, FreeZe does not list them) by each of
    # sar_angles_deg; each rotated pose gets a short ICP (icp_screen_iterations); those that fit the depth about as
    # well (S_ICP >= sar_geo_ratio x the refined pose's) are geometrically ambiguous, and the visual evidence
    # decides among them: the mean cosine of the visual part of the fused descriptors of P_T^sparse and of their
    # nearest query points (within tau_inlier) — or S_render when render_compare is on. Rotations equivalent under
    # the listed symmetries (models_info) are skipped: the metrics cannot tell them apart
    sar: bool = False
    sar_angles_deg: tuple = (90.0, 180.0, 270.0)
    sar_geo_ratio: float = 0.9
    sar_margin: float = 0.05  # a rotation replaces the pose only if its visual score is higher by at least this
    # render-and-compare (FreeZeV2-Accurate): S_render = agreement of the frozen visual backbone's maps of the
    # image crop (the candidate's square box, background outside the mask blacked out, as for the target
    # features) and of the object rendered in colour at the pose, over the candidate mask: mean over the mask's
    # feature cells of max(cos, 0) where the rendering covers the cell (0 where it does not). S_final gets the
    # factor S_render^delta. Rendered only for the render_hypotheses best screened hypotheses (and SAR's kept
    # rotations), never per RANSAC hypothesis; of the best few, one whose S_final without S_render is below the
    # best rendered S_final cannot win (S_render <= 1) and is not rendered
    render_compare: bool = False
    delta: float = 1.0
    render_hypotheses: int = 3
    render_crop_size: int = 224
    # the colour render 4x multisampled (pyrender's default, as the query views); false: one sample per pixel at its
    # centre (edges not anti-aliased), about 2.5x cheaper on a CPU OpenGL (llvmpipe shades every sample). Measured
    # with false: refinement CPU -30 % more; lmo-semireal AR equal (0.658), synth default oracle equal, noisy
    # AR_MSSD 0.656 -> 0.650 (one target of 148)
    render_msaa: bool = True

    def __post_init__(self):
        if not float(self.icp_relative_change) >= 0 or int(self.icp_source_stride) < 1:
            raise ConfigError(f"refinement: icp_relative_change must be >= 0 and icp_source_stride >= 1; got "
                              f"{self.icp_relative_change}, {self.icp_source_stride}")


@dataclass(frozen=True)
class NMSConfig:
    """Non-maximum suppression over translations."""

    dist_rel: float = 0.1  # suppress if translations closer than this x diameter


@dataclass(frozen=True)
class BackendConfig:
    """Feature backends, by registered name, with their options."""

    visual: str = "xfeat"  # "xfeat" | "dinov2"
    geometric: str = "fpfh"  # "fpfh" | "gedi"
    dinov2_checkpoint: str = ""  # local path (torch-hub dir or .pth); required for dinov2
    dinov2_arch: str = "vitl14"
    dinov2_layer: int = 18
    gedi_checkpoint: str = ""  # local path; required for gedi
    device: str = "cpu"


@dataclass(frozen=True)
class MethodConfig:
    """The whole FreeZeV2 configuration."""

    name: str = "freezev2"
    task: Literal["localization", "detection"] = "localization"
    seed: int = 0
    ingestion: IngestionConfig = field(default_factory=IngestionConfig)
    backends: BackendConfig = field(default_factory=BackendConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    matching: MatchingConfig = field(default_factory=MatchingConfig)
    refinement: RefinementConfig = field(default_factory=RefinementConfig)
    nms: NMSConfig = field(default_factory=NMSConfig)
