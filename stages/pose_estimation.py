"""The FreeZeV2 pipeline as declarations (:data:`REGISTRY`), the stage functions they name, and the
pipeline's rules: which error skips a candidate (:func:`~bopbench.stages.stage_registry.is_candidate_error`),
the per-candidate RANSAC seed (:func:`candidate_seed` of the candidate's content digest), the inputs SAR
and render-and-compare need (:func:`refinement_needs`), the per-image NMS grouping by object
(:func:`image_nms`, each pose's own diameter).

The DAG (``pipelines/nodes.py``) runs each declaration as its own cached node; :func:`candidate_pose` and
:func:`image_poses` run the same declarations in one process (tests, benchmarks) and time them.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from bopbench.core.stage_names import STAGE_NAMES, stage_name
from bopbench.stages.backends.device import device_kind
from bopbench.stages.config import MethodConfig
from bopbench.stages.segmentation_ingestion import (Candidate, ImageCandidates, SegmenterCandidates,
                                                    candidate_digest, candidate_masks, union_candidates)
from bopbench.stages.stage_registry import (LazyType, Registry, StageSpec, is_candidate_error,  # noqa: F401
                                            run_candidate, run_image)

# the stage modules (torch, Open3D, numba) are imported where a stage runs, not when the registry is read
TargetFeatures = LazyType("bopbench.stages.target_features", "TargetFeatures")
CoarsePose = LazyType("bopbench.stages.matching", "CoarsePose")
RefinedPose = LazyType("bopbench.stages.refinement", "RefinedPose")
QueryFeatures = LazyType("bopbench.stages.query_caching", "QueryFeatures")


@dataclass(frozen=True)
class CandidatePose:
    """One candidate's chain: its refined and coarse pose and the seconds of each stage.

    ``target`` is the TargetFeatures (None when the mask gave no usable points: then the
    poses are invalid and ``reason`` says why).
    """

    refined: RefinedPose
    coarse: CoarsePose | None
    target: object | None = field(repr=False)
    seconds: dict
    reason: str = ""


def invalid_pose(candidate: Candidate, diameter: float, score_kind: str, reason_seconds: float = 0.0) -> RefinedPose:
    """A RefinedPose with ``valid=False`` and zero scores for a candidate that yielded no target points."""
    return RefinedPose.type()(
        R=np.eye(3), t=np.zeros(3), s_coarse=0.0, s_fine=0.0, s_icp=0.0, s_final=0.0, s_icp_visible=0.0,
        icp_fitness=0.0, icp_rmse=0.0, n_icp_source=0, n_dense=0, valid=False, seconds=reason_seconds,
        coarse_seconds=0.0, obj_id=int(candidate.obj_id), segmenter=candidate.segmenter,
        mask_score=float(candidate.score), det_index=int(candidate.det_index), diameter=float(diameter),
        score_kind=score_kind,
    )


def candidate_seed(seed: int, cand_digest: str) -> int:
    """Deterministic per-candidate RANSAC seed: from the run seed and the candidate's content
    digest, so that one candidate gets the same pose in every ensemble and scheduling order."""
    words = [int(cand_digest[i:i + 8], 16) for i in range(0, min(len(cand_digest), 32), 8)]
    return int(np.random.SeedSequence([int(seed), *words]).generate_state(1)[0])


def candidate_target(image_rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, candidate: Candidate, query: object,
                     cfg: MethodConfig, visual: object, geometric: object) -> TargetFeatures:
    """Stage target_features: the target features of one candidate mask (raises what
    :func:`is_candidate_error` may skip)."""
    from bopbench.stages.target_features import target_features

    return target_features(image_rgb, depth_mm, K, candidate, query, cfg.target, visual, geometric)


def candidate_coarse(target_features: TargetFeatures, query: object, cfg: MethodConfig, seed: int,
                     obj: object | None = None) -> CoarsePose:
    """Stage matching: the coarse pose; ``seed`` = :func:`candidate_seed`; obj: the ObjectInfo (its
    symmetries; None: asymmetric)."""
    from bopbench.stages.matching import coarse_pose, pose_symmetries

    syms = pose_symmetries(obj) if obj is not None else None
    return coarse_pose(target_features, query, cfg.matching, seed, device=cfg.backends.device, symmetries=syms)


def refinement_needs(cfg: MethodConfig) -> tuple[str, ...]:
    """The named inputs of the refinement under ``cfg``: SAR adds the object (its symmetries);
    render-and-compare adds the image, the object's mesh and the visual backbone."""
    base = ("matching", "target_features", "query", "cfg", "candidate")
    r = cfg.refinement
    if r.render_compare:
        return base + ("obj", "image_rgb", "K", "mesh", "mesh_key", "visual")
    return base + (("obj",) if r.sar else ())


def candidate_refined(matching: CoarsePose, target_features: TargetFeatures, query: object, cfg: MethodConfig,
                      candidate: Candidate | None, obj: object | None = None, image_rgb: np.ndarray | None = None,
                      K: np.ndarray | None = None, mesh: object | None = None, mesh_key: str = "",
                      visual: object | None = None) -> RefinedPose:
    """Stage refinement: the refined, scored pose of the coarse pose ``matching``; obj, image_rgb, K, mesh, its
    content key and the visual backend: for SAR and render-and-compare (:func:`refinement_needs`)."""
    from bopbench.stages.refinement import refined_pose, refinement_inputs

    image = (image_rgb, K) if image_rgb is not None else None
    kw = refinement_inputs(cfg, candidate, obj, image, mesh, mesh_key, lambda: visual)
    return refined_pose(matching, target_features, query, cfg.refinement, candidate, **kw)


def image_final_poses(by_obj: Mapping[int, list], inst_count: Callable[[int], int | None], nms: Callable) -> list:
    """The final poses of one image: ``nms(poses, inst_count(obj_id))`` per object, in ascending obj_id.

    Returns ``[(obj_id, pose), ...]``. ``nms`` is :func:`nms_rule` of the config (or a stand-in); a
    localization object without an instance count is not skipped: NMS rejects it (DataError).
    """
    return [(obj_id, p) for obj_id in sorted(by_obj) for p in nms(by_obj[obj_id], inst_count(obj_id))]


def by_object(candidates: ImageCandidates, poses: list) -> dict[int, list]:
    """``{obj_id: [pose, ...]}`` of one image's per-candidate poses (candidates' order; None: skipped)."""
    out: dict[int, list] = {}
    for c, p in zip(candidates.candidates, poses):
        if p is not None:  # a skipped candidate takes no part in NMS
            out.setdefault(c.obj_id, []).append(p)
    return out


def nms_rule(cfg: MethodConfig, task: str | None = None) -> Callable:
    """The pipeline's NMS of one object's poses: each pose's own diameter, ``cfg.nms``, ``task`` (default ``cfg.task``)."""
    from bopbench.stages.nms import final_poses

    return lambda poses, n: final_poses(poses, n, None, cfg.nms, cfg.task if task is None else task)


@dataclass(frozen=True)
class FinalPoses:
    """The final poses of one image: ``obj_id`` (n,) int64, ``score`` (n,) float64, ``R`` (n, 3, 3),
    ``t`` (n, 3) mm (float64). ``kept``: the pose records kept (in one process only; not stored)."""

    obj_id: np.ndarray
    score: np.ndarray
    R: np.ndarray
    t: np.ndarray
    kept: tuple = field(default=(), compare=False, repr=False)

    @classmethod
    def of(cls, kept: list) -> "FinalPoses":
        """From ``[(obj_id, pose)]`` (a pose has ``R``, ``t``, ``s_final``)."""
        return cls(np.array([o for o, _ in kept], np.int64),
                   np.array([float(p.s_final) for _, p in kept], np.float64),
                   np.array([np.asarray(p.R, float).reshape(3, 3) for _, p in kept], np.float64).reshape(-1, 3, 3),
                   np.array([np.asarray(p.t, float).reshape(3) for _, p in kept], np.float64).reshape(-1, 3),
                   tuple(p for _, p in kept))

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"obj_id": self.obj_id, "score": self.score, "R": self.R, "t": self.t}

    @classmethod
    def from_arrays(cls, d: dict) -> "FinalPoses":
        return cls(d["obj_id"], d["score"], d["R"], d["t"])

    def node_meta(self) -> dict:
        return {"n_poses": len(self.obj_id)}


def image_nms(candidates: ImageCandidates, refinement: list, cfg: MethodConfig) -> FinalPoses:
    """Stage nms: the final poses of one image, NMS per object (:func:`nms_rule`) over its refined poses."""
    return FinalPoses.of(image_final_poses(by_object(candidates, refinement), candidates.inst_count, nms_rule(cfg)))


def segmenter_candidates(segmenter: str, segmenter_detections: list, targets: list,
                         cfg: MethodConfig) -> SegmenterCandidates:
    """Stage ingestion: the candidate masks of one segmenter over every target image."""
    return SegmenterCandidates(candidate_masks({segmenter: segmenter_detections}, targets, cfg.ingestion, cfg.task))


def ensemble_candidates(ingestion: list, cfg: MethodConfig) -> ImageCandidates:
    """Stage candidates: one image's candidates of an ensemble, the union of its segmenters' ingestion
    results for that image (:func:`~bopbench.stages.segmentation_ingestion.union_candidates`)."""
    return union_candidates(ingestion, cfg.task)


def object_query(mesh, obj, cfg: MethodConfig, visual, geometric) -> QueryFeatures:
    """Stage query_caching: the query features of one object model (offline)."""
    from bopbench.core.renderer import get_renderer
    from bopbench.stages.query_caching import query_features

    renderer = get_renderer(cfg.query.image_size, cfg.query.image_size)
    return query_features(mesh, obj, cfg.query, visual, geometric, renderer)


# -- the config fields each stage reads (hashed into its keys) ------------------------------------

def backend_fields(cfg: MethodConfig) -> dict:
    """The backend config with the device KIND (cpu | cuda), not its index: a GPU's results may
    differ from the CPU's in the last bits, but not between two GPUs."""
    b = dataclasses.asdict(cfg.backends)
    b["device"] = device_kind(cfg.backends.device)
    return b


def _refinement_config(cfg: MethodConfig) -> dict:
    # render-and-compare runs the visual backbone on the masked image
    return {"refinement": dataclasses.asdict(cfg.refinement),
            **({"backends": backend_fields(cfg), "target.mask_background": cfg.target.mask_background}
               if "visual" in refinement_needs(cfg) else {})}


_S = "bopbench.stages."
REGISTRY = Registry((
    StageSpec(stage_name("ingestion", STAGE_NAMES), segmenter_candidates,
              ("segmenter", "segmenter_detections", "targets", "cfg"),
              SegmenterCandidates, lambda cfg: {"ingestion": dataclasses.asdict(cfg.ingestion), "task": cfg.task},
              (_S + "segmentation_ingestion",)),
    StageSpec(stage_name("candidates", STAGE_NAMES), ensemble_candidates, ("ingestion", "cfg"), ImageCandidates,
              lambda cfg: {}, (_S + "segmentation_ingestion",)),
    StageSpec(stage_name("query_caching", STAGE_NAMES), object_query, ("mesh", "obj", "cfg", "visual", "geometric"),
              QueryFeatures, lambda cfg: {"query": dataclasses.asdict(cfg.query), "backends": backend_fields(cfg)},
              (_S + "query_caching", _S + "backends", "bopbench.core.renderer")),
    StageSpec(stage_name("target_features", STAGE_NAMES), candidate_target,
              ("image_rgb", "depth_mm", "K", "candidate", "query", "cfg", "visual", "geometric"), TargetFeatures,
              lambda cfg: {"target": dataclasses.asdict(cfg.target), "backends": backend_fields(cfg)},
              (_S + "target_features", _S + "backends", _S + "query_caching"),
              inputs=("image", "candidate", "query"), skips=True),
    StageSpec(stage_name("matching", STAGE_NAMES), candidate_coarse, ("target_features", "query", "cfg", "seed", "obj"),
              CoarsePose, lambda cfg: {"matching": dataclasses.asdict(cfg.matching),
                                       "device": device_kind(cfg.backends.device)},
              (_S + "matching", _S + "target_features", _S + "query_caching"),
              inputs=("target_features", "query"), deps=("target_features",), seeded=True),
    StageSpec(stage_name("refinement", STAGE_NAMES), candidate_refined, refinement_needs, RefinedPose,
              _refinement_config, (_S + "refinement", _S + "target_features", _S + "query_caching"),
              inputs=("matching", "target_features", "query"), deps=("matching",)),
    StageSpec(stage_name("nms", STAGE_NAMES), image_nms, ("candidates", "refinement", "cfg"), FinalPoses,
              lambda cfg: {"nms": dataclasses.asdict(cfg.nms), "task": cfg.task}, (_S + "nms",),
              inputs=("candidates", "refinement"), deps=("refinement",)),
))
"""The FreeZeV2 pipeline (the stages of :data:`bopbench.core.stage_names.STAGE_NAMES`, in order)."""

STAGES = tuple(s.name for s in REGISTRY.online())


def candidate_pose(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    candidate: Candidate,
    query: object,
    cfg: MethodConfig,
    visual: object,
    geometric: object,
    seed: int | None = None,
    scene_id: int = -1,
    im_id: int = -1,
    obj: object | None = None,
    mesh: object | None = None,
) -> CandidatePose:
    """Target features, coarse pose and refined pose of one candidate mask: the per-candidate
    declarations of :data:`REGISTRY` run in memory (:func:`~bopbench.stages.stage_registry.run_candidate`).

    Args: rgb (H, W, 3) uint8; depth_mm (H, W) float32 mm; K (3, 3); candidate from
    ingestion; query: the object's QueryFeatures; cfg: the method config; visual/geometric:
    backends; seed: the run seed (default ``cfg.seed``; the candidate's RANSAC seed is
    :func:`candidate_seed` of it and the candidate's digest, as in the DAG); obj: the object's
    ObjectInfo (its symmetries, for the hypotheses and SAR; None: treated as asymmetric); mesh:
    its Mesh (needed by render-and-compare). A target-features error that
    :func:`is_candidate_error` accepts gives an invalid pose with its ``reason``.
    """
    seed = cfg.seed if seed is None else seed
    values = dict(image_rgb=rgb, depth_mm=depth_mm, K=K, candidate=candidate, query=query, cfg=cfg, visual=visual,
                  geometric=geometric, seed=candidate_seed(seed, candidate_digest(candidate)), obj=obj, mesh=mesh,
                  mesh_key=_mesh_key(mesh))
    res, secs, why = run_candidate(REGISTRY, values, cfg)
    if "refinement" not in res:
        bad = replace(invalid_pose(candidate, query.diameter, cfg.refinement.score), scene_id=scene_id, im_id=im_id)
        return CandidatePose(refined=bad, coarse=res.get("matching"), target=res.get("target_features"),
                             seconds=secs, reason=why)
    ref = replace(res["refinement"], scene_id=int(scene_id), im_id=int(im_id))
    return CandidatePose(refined=ref, coarse=res["matching"], target=res["target_features"], seconds=secs,
                         reason=res["matching"].reason)


def _mesh_key(mesh) -> str:
    """A content key of a mesh for the renderer's upload cache ("" without a mesh)."""
    if mesh is None:
        return ""
    import hashlib

    h = hashlib.sha1(np.ascontiguousarray(mesh.vertices).tobytes())
    h.update(np.ascontiguousarray(mesh.faces).tobytes())
    if mesh.vertex_colors is not None:
        h.update(np.ascontiguousarray(mesh.vertex_colors).tobytes())
    return "mesh-" + h.hexdigest()[:16]


def image_poses(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    K: np.ndarray,
    candidates: ImageCandidates,
    queries: dict,
    cfg: MethodConfig,
    visual: object,
    geometric: object,
    seed: int | None = None,
    objects: dict | None = None,
    meshes: dict | None = None,
) -> tuple[list[RefinedPose], dict, list[CandidatePose]]:
    """All final poses of one image: :func:`candidate_pose` per candidate, then the per-image
    declarations of :data:`REGISTRY` (NMS) in memory.

    Args:
        candidates: the image's ingestion result; queries: ``{obj_id: QueryFeatures}``
            (candidates of objects without a query are skipped); objects: ``{obj_id: ObjectInfo}``
            (symmetries; None: none); meshes: ``{obj_id: Mesh}`` (for render-and-compare); seed: the
            run seed (default ``cfg.seed``).
    Returns:
        (final poses, seconds per stage summed over the image's candidates, per-candidate chains).
    """
    secs = {s: 0.0 for s in STAGES}
    chains: list[CandidatePose] = []
    refined: list = []
    for cand in candidates.candidates:
        if cand.obj_id not in queries:
            refined.append(None)
            continue
        ch = candidate_pose(rgb, depth_mm, K, cand, queries[cand.obj_id], cfg, visual, geometric, seed,
                            candidates.scene_id, candidates.im_id, (objects or {}).get(cand.obj_id),
                            (meshes or {}).get(cand.obj_id))
        chains.append(ch)
        refined.append(ch.refined if ch.target is not None else None)
        for k, v in ch.seconds.items():
            secs[k] += v
    res, image_secs = run_image(REGISTRY, {"candidates": candidates, "cfg": cfg}, {"refinement": refined}, cfg)
    secs.update(image_secs)
    return list(res[REGISTRY.final()].kept), secs, chains
