"""The paper's recipe, field by field: what FreeZeV2's paper says of each config field.

One record per dotted config key (``bopbench.pipelines.config.valid_keys``): the paper's value with the
line of ``freezev2-paper.tex`` that states it and its words, or :data:`SILENT` where the paper states no
value (then the value the ``freezev2-paper`` preset takes is ours, and docs/deviations.md says why). Keys of
:data:`RUN_FIELDS` say how or where a run executes, not what the method computes; they have no record.

This is the single source of the paper's values: the preset ``freezev2-paper`` must agree with it, and every
shipped preset's difference from it must have its row in docs/deviations.md
(tests/pipelines/test_deviations.py checks both).
"""
from __future__ import annotations

from dataclasses import dataclass

PAPER_PRESET = "freezev2-paper"
"""The preset that applies the paper's value of every field the paper states."""

SILENT = object()
"""The paper states no value for the field."""

RUN_FIELDS = frozenset({"name", "task", "seed", "backends.dinov2_checkpoint", "backends.gedi_checkpoint",
                        "backends.device", "query.n_views_batch", "matching.batch_size"})
"""Keys that are no part of the method: the run's name, task and seed, where weights lie, the device, batch sizes."""


@dataclass(frozen=True)
class PaperValue:
    """What the paper says of one field: ``value`` (or :data:`SILENT`), the .tex ``line`` and its ``words``."""

    value: object
    line: str
    words: str

    @property
    def silent(self) -> bool:
        return self.value is SILENT


def _p(value, line: str, words: str) -> PaperValue:
    return PaperValue(value, line, words)


def _s(line: str, words: str) -> PaperValue:
    return PaperValue(SILENT, line, words)


RECIPE: dict[str, PaperValue] = {
    # -- segmentation ingestion
    "ingestion.m_rule": _p("n_plus", "L558", "M = N + 1, where N is the number of expected object instances"),
    "ingestion.extra_masks": _p(1, "L558", "M = N + 1"),
    "ingestion.masks_factor": _s("L724", "M = 2N only in FreeZeV2-Accurate; unused with m_rule = n_plus"),
    "ingestion.detection_max_masks": _p(100, "L559", "In the 6D detection setting, we set M = 100"),
    "ingestion.tau_mask": _p(0.4, "L559", "discard masks with confidence scores below a threshold tau_mask = 0.4"),
    # -- backends
    "backends.visual": _p("dinov2", "L446, L555", "we use DINOv2 ... ViT-giant DINOv2"),
    "backends.geometric": _p("gedi", "L447, L560", "we use GeDi"),
    "backends.dinov2_arch": _p("vitg14", "L555", "ViT-giant DINOv2"),
    "backends.dinov2_layer": _s("L555", "patch features from intermediate layers as proposed in FoundPose (no layer)"),
    # -- query
    "query.n_points_raw": _s("L452", "We begin by sampling N_Q^raw surface points ... Poisson disk sampling"),
    "query.n_points": _p(5000, "L556", "For P_Q and P_T^dense we use 5k and 3k points"),
    "query.icosphere_subdivisions": _p(2, "L553", "We render 162 templates per object using the viewpoints of CNOS"),
    "query.image_size": _p(480, "L554", "approximately 50% of the width and height in a 480 x 480 image"),
    "query.object_fill": _p(0.5, "L554", "the object occupies approximately 50% of the width and height"),
    "query.min_views": _p(18, "L553", "visible from at least V=18 views"),
    "query.visibility_tol_rel": _s("L456", "features from all viewpoints where it is visible (no visibility test)"),
    "query.view_weight": _s("L459", "weighted average of the per-view DINOv2 features (no weights)"),
    "query.geo_scales": _p((0.3, 0.4), "L561-562", "local neighbours occupying 30% and 40% of the object's diameter"),
    "query.geo_dim": _p(32, "L561", "32-dimensional GeDi features"),
    "query.geo_pca": _p(False, "L463-465", "[norm(PCA(f_vis)), norm(f_geo)]: PCA reduces the visual descriptors"),
    "query.crop_size": _s("L454", "process each view with the frozen DINOv2 encoder (no input size)"),
    "query.geo_voxel_rel": _s("L459", "a geometric descriptor f_geo^i using the frozen GeDi encoder (no support)"),
    "query.normal_radius_rel": _s("L447", "GeDi (no normals; FPFH needs them)"),
    "query.geo_source": _p("model", "L459", "for each p_Q^i in P_Q ... f_geo^i using the frozen GeDi encoder"),
    "query.vis_rotations": _p(1, "L454", "process each view with the frozen DINOv2 encoder"),
    "query.photometric": _p("none", "L454", "process each view with the frozen DINOv2 encoder"),
    # -- target
    "target.mode": _p("sparse", "L471", "sampling a 16 x 16 grid of patches"),
    "target.grid_size": _p(16, "L471", "a 16 x 16 grid of patches within the smallest square box enclosing the mask"),
    "target.n_dense_points": _p(3000, "L556", "For P_Q and P_T^dense we use 5k and 3k points"),
    "target.dense_max_points": _s("L471", "(dense targets are FreeZe's, not FreeZeV2's; unused in sparse mode)"),
    "target.crop_size": _s("L473", "visual features at these locations using the frozen DINOv2 encoder"),
    "target.depth_outlier_rel": _p(0.0, "L478", "a denser point cloud P_T^dense from the depth map within the "
                                                "same masked region (no filter)"),
    "target.geo_support": _p("dense", "L479", "based on its local neighborhood in P_T^dense"),
    "target.mask_background": _s("L473", "(what the encoder sees outside the mask is not said)"),
    "target.min_points": _s("L472", "N_T <= 256 by design (no minimum)"),
    "target.vis_rotations": _p(1, "L473", "visual features ... using the frozen DINOv2 encoder"),
    "target.photometric": _p("none", "L473", "visual features ... using the frozen DINOv2 encoder"),
    # -- matching
    "matching.k": _p(10, "L557", "a top-k strategy with k = 10"),
    "matching.ransac_iterations": _p(10000, "L565", "We run parallelized RANSAC on GPU for 10,000 iterations"),
    "matching.ransac_min_valid": _p(0, "L565", "for 10,000 iterations (a fixed budget)"),
    "matching.ransac_max_factor": _s("L565", "(no top-up; unused with ransac_min_valid = 0)"),
    "matching.tau_inlier_rel": _p(0.03, "L564", "Thresholds tau_inlier and tau_ICP are set to 3% of the diameter"),
    "matching.edge_ratio_min": _s("L506", "relative edge lengths between query and target pairs are inconsistent"),
    "matching.score": _p("feature", "L521", "The pose hypothesis with the highest score S_feat^coarse is selected"),
    "matching.s_feat_form": _p("sum", "L517", "S_feat^coarse = 1/|P_T^sparse| sum_{(j,i) in I} cos(f_T^j, f_Q^i)"),
    "matching.n_hypotheses": _p(1, "L521, L525", "we refine the coarse pose associated with the highest score"),
    "matching.symmetry_aware_hypotheses": _s("L521", "(one hypothesis per mask; unused with n_hypotheses = 1)"),
    "matching.visual_weight": _p(0.5, "L463-465", "[norm(PCA(f_vis)), norm(f_geo)] ... a balanced contribution"),
    # -- refinement
    "refinement.icp_max_iterations": _s("L528", "refined via ICP (no iteration count)"),
    "refinement.icp_screen_iterations": _s("L525", "(one hypothesis per mask; unused with n_hypotheses = 1)"),
    "refinement.icp_max_corr_rel": _p(0.03, "L529-533, L564", "aligns P_Q to P_T^dense by maximizing the inlier "
                                                              "ratio ... tau_ICP set to 3% of the diameter"),
    "refinement.icp_relative_change": _s("L528", "refined via ICP (no convergence test)"),
    "refinement.icp_source_stride": _p(1, "L529", "aligns P_Q to P_T^dense"),
    "refinement.tau_icp_rel": _p(0.03, "L564", "Thresholds tau_inlier and tau_ICP are set to 3% of the diameter"),
    "refinement.alpha": _p(1.0, "L843", "Table 4 row 8 (ours): alpha=1"),
    "refinement.beta": _p(1.0, "L843", "Table 4 row 8 (ours): beta=1"),
    "refinement.gamma": _p(1.0, "L843", "Table 4 row 8 (ours): gamma=1"),
    "refinement.score": _p("feature", "L534", "S_feat^fine, using the same formulation as Eq. 5"),
    "refinement.icp_method": _p("point_to_point", "L528", "refined via ICP [Besl & McKay 1992], the point-to-point "
                                                          "ICP"),
    "refinement.icp_visible_only": _p(False, "L529", "aligns P_Q to P_T^dense"),
    "refinement.sar": _p(False, "L724", "SAR only in FreeZeV2-Accurate"),
    "refinement.sar_angles_deg": _s("L724", "(SAR is FreeZe's; unused without SAR)"),
    "refinement.sar_geo_ratio": _s("L724", "(unused without SAR)"),
    "refinement.sar_margin": _s("L724", "(unused without SAR)"),
    "refinement.render_compare": _p(False, "L724", "render-and-compare scoring only in FreeZeV2-Accurate"),
    "refinement.delta": _s("L724", "comparing visual features of the input image and the rendered pose (no weight)"),
    "refinement.render_hypotheses": _s("L724", "(unused without render-and-compare)"),
    "refinement.render_crop_size": _s("L724", "(unused without render-and-compare)"),
    "refinement.render_msaa": _s("L724", "(unused without render-and-compare)"),
    # -- NMS
    "nms.dist_rel": _s("L546", "NMS ... based on their translation distance (no threshold)"),
}
"""Dotted config key → what the paper says of it (every key but :data:`RUN_FIELDS`)."""


def paper_values() -> dict[str, object]:
    """The fields the paper states, with its values (dotted key → value; tuples as lists, as ``config_flat``)."""
    return {k: list(r.value) if isinstance(r.value, tuple) else r.value for k, r in RECIPE.items() if not r.silent}


DEVIATIONS: dict[str, tuple[str, ...]] = {
    "geo-source": ("query.geo_source",),
    "vis-rotations": ("query.vis_rotations", "target.vis_rotations"),
    "depth-filter": ("target.depth_outlier_rel",),
    "geo-support": ("target.geo_support",),
    "ransac-top-up": ("matching.ransac_min_valid",),
    "s-feat-best": ("matching.s_feat_form",),
    "hypotheses": ("matching.n_hypotheses",),
    "icp-corr": ("refinement.icp_max_corr_rel",),
    "icp-method": ("refinement.icp_method",),
    "icp-visible": ("refinement.icp_visible_only",),
    "icp-cost": ("refinement.icp_relative_change", "refinement.icp_source_stride"),
}
"""The offline default's deviations from the paper that can be reverted one at a time (``bench --suite
deviations``), by name → the fields reverted together (to ``freezev2-paper``'s values). The backends, and
``query.geo_pca`` (FPFH's 33 dimensions need it), are forced by the offline backends and have no entry."""
