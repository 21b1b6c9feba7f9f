"""DAG node functions: one per stage, each run on a Dask worker.

A node is called as ``node(ctx, spec, *upstream_meta)`` (:class:`NodeSpec`). It

1. returns the stored metadata at once if ``key`` is already in the cache (``ran=False``);
2. returns a failed record without running if an upstream node failed;
3. otherwise reads its inputs from the cache by key, calls the pure stage function from
   :class:`StageSet`, writes the value to the cache (npz, atomically, metadata last), and
   returns the metadata.

Only the metadata travels through the scheduler: ``{"key", "stage", "unit", "ok",
"reason", "ran", "seconds", ...}`` (a few hundred bytes), never the stage values.

A failure inside one image (bad depth, empty mask, a backend error) becomes
``ok=False`` with its ``reason``; failed nodes are not cached, so a rerun retries them.
Per-candidate data errors (e.g. one empty mask) skip that candidate and are counted in
the image's ``skipped`` field; the image fails only when an error is image-wide or every
candidate failed.

Per-process memo tables hold the objects that are expensive to build and immutable:
opened datasets, feature backends, and query features (keyed by their content key, so they
can never go stale).
"""
from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from bopbench.core.errors import BackendError, BopbenchError, DataError
from bopbench.pipelines.cache import Cache
from bopbench.stages.config import MethodConfig

# Code version of each stage: bump to invalidate its cache entries (and its dependants').
STAGE_VERSIONS = {
    "ingestion": "1",
    "candidates": "1",
    "query_caching": "1",
    "target_features": "1",
    "matching": "1",
    "refinement": "1",
    "nms": "1",
}
ONLINE_STAGES = ("target_features", "matching", "refinement", "nms")

_memo_lock = threading.Lock()
_memo: dict[tuple, object] = {}


def memo(key: tuple, build):
    """Per-process memo of immutable, expensive objects (datasets, backends, query features)."""
    with _memo_lock:
        if key in _memo:
            return _memo[key]
    value = build()
    with _memo_lock:
        return _memo.setdefault(key, value)


@dataclasses.dataclass(frozen=True)
class NodeSpec:
    """What identifies one node: its key, its unit and the keys it reads.

    Wrapped in an object so that Dask does not mistake the key strings for graph
    dependencies (only the explicit ``*deps`` arguments are dependencies).

    Attributes:
        key: the node's cache key (= Dask key).
        unit: segmenter name, obj_id, or ``(scene_id, im_id)``.
        refs: named input keys read from the cache (``{"candidates": ..., "target_features": ...}``).
        query: ``{str(obj_id): query key}`` of the objects the node reads.
        arg: a free string argument (the detection file path of an ingestion node).
    """

    key: str
    unit: object
    refs: tuple = ()
    query: tuple = ()
    arg: str = ""

    def ref(self, name: str) -> str:
        return dict(self.refs)[name]

    def query_keys(self) -> dict[str, str]:
        return dict(self.query)


@dataclasses.dataclass(frozen=True)
class NodeContext:
    """What every node needs, small and picklable (travels with the graph).

    Attributes:
        bop_root: BOP_ROOT (the dataset is ``bop_root/dataset``); dataset, split: as opened.
        cache_root: cache folder (shared by every worker).
        cfg: the frozen method configuration.
        stages: the stage implementations (:class:`StageSet`; tests may substitute their own).
    """

    bop_root: str
    dataset: str
    split: str
    cache_root: str
    cfg: MethodConfig
    stages: "StageSet"

    @property
    def cache(self) -> Cache:
        return Cache(self.cache_root)

    def open_dataset(self):
        from bopbench.datasets.bop import BopDataset

        return memo(("dataset", self.bop_root, self.dataset, self.split),
                    lambda: BopDataset.open(Path(self.bop_root), self.dataset, self.split))


class StageSet:
    """The FreeZeV2 stage functions behind the nodes (imported lazily from bopbench.stages).

    Subclass to substitute stand-ins (tests). Every value crossing the cache is converted
    with ``to_arrays`` / ``from_arrays`` (CONTRACTS.md, "Serialisation").
    """

    # -- ingestion --------------------------------------------------------------------------
    def candidate_masks(self, detections_by_segmenter, targets, cfg, task):
        from bopbench.stages.segmentation_ingestion import candidate_masks

        return candidate_masks(detections_by_segmenter, targets, cfg.ingestion, task)

    def candidates_to_arrays(self, cands):
        from bopbench.stages.segmentation_ingestion import candidates_to_arrays

        return candidates_to_arrays(cands)

    def candidates_from_arrays(self, d):
        from bopbench.stages.segmentation_ingestion import candidates_from_arrays

        return candidates_from_arrays(d)

    def image_candidates_from_arrays(self, d):
        from bopbench.stages.segmentation_ingestion import ImageCandidates

        return ImageCandidates.from_arrays(d)

    # -- backends ---------------------------------------------------------------------------
    def backends(self, cfg: MethodConfig):
        """(visual, geometric) backends for ``cfg.backends``, built once per process."""
        from bopbench.stages.backends import get_geometric, get_visual

        b = cfg.backends
        return memo(("backends", b), lambda: (get_visual(b.visual, cfg=b), get_geometric(b.geometric, cfg=b)))

    # -- query caching ----------------------------------------------------------------------
    def query_features(self, mesh, obj, cfg: MethodConfig):
        from bopbench.core.renderer import get_renderer
        from bopbench.stages.query_caching import query_features

        visual, geometric = self.backends(cfg)
        renderer = get_renderer(cfg.query.image_size, cfg.query.image_size)
        return query_features(mesh, obj, cfg.query, visual, geometric, renderer)

    def query_to_arrays(self, q) -> dict:
        return q.to_arrays()

    def query_from_arrays(self, d):
        from bopbench.stages.query_caching import QueryFeatures

        return QueryFeatures.from_arrays(d)

    # -- online stages ----------------------------------------------------------------------
    def target_features(self, rgb, depth_mm, K, candidate, query, cfg: MethodConfig):
        from bopbench.stages.target_features import target_features

        visual, geometric = self.backends(cfg)
        return target_features(rgb, depth_mm, K, candidate, query, cfg.target, visual, geometric)

    def target_from_arrays(self, d):
        from bopbench.stages.target_features import TargetFeatures

        return TargetFeatures.from_arrays(d)

    def coarse_pose(self, target, query, cfg: MethodConfig, seed: int):
        from bopbench.stages.matching import coarse_pose

        return coarse_pose(target, query, cfg.matching, seed)

    def coarse_from_arrays(self, d):
        from bopbench.stages.matching import CoarsePose

        return CoarsePose.from_arrays(d)

    def refined_pose(self, coarse, target, query, cfg: MethodConfig, candidate=None):
        from bopbench.stages.refinement import refined_pose

        return refined_pose(coarse, target, query, cfg.refinement, candidate)

    def refined_from_arrays(self, d):
        from bopbench.stages.refinement import RefinedPose

        return RefinedPose.from_arrays(d)

    def final_poses(self, refined: list, inst_count, cfg: MethodConfig, task: str) -> list:
        from bopbench.stages.nms import final_poses

        return final_poses(refined, inst_count, None, cfg.nms, task)  # None: each pose's own diameter

    def pose_of(self, refined) -> tuple[np.ndarray, np.ndarray, float]:
        """(R (3,3), t (3,) mm, score) of a refined pose."""
        return np.asarray(refined.R, float), np.asarray(refined.t, float), float(refined.s_final)

    def is_candidate_error(self, exc: BaseException) -> bool:
        """Errors that skip one candidate (bad/empty mask, no valid depth) instead of the image."""
        return isinstance(exc, (DataError, ValueError)) and not isinstance(exc, BackendError)


# -- helpers -----------------------------------------------------------------------------------

def _meta(key: str, stage: str, unit: object, **kw) -> dict:
    out = {"key": key, "stage": stage, "unit": unit, "ok": True, "reason": "", "ran": False, "seconds": 0.0}
    out.update(kw)
    return out


def _reason(exc: BaseException) -> str:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    return f"{type(exc).__name__}: {msg}"[:500]


def _upstream_failure(key, stage, unit, deps) -> dict | None:
    for d in deps:
        if not d.get("ok", False):
            return _meta(key, stage, unit, ok=False, reason=d.get("reason", "upstream failed"),
                         failed_stage=d.get("failed_stage", d.get("stage")))
    return None


def _prefixed(items: list[dict], prefix: str = "c") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"n_items": np.array(len(items), dtype=np.int64)}
    for i, d in enumerate(items):
        for k, v in d.items():
            out[f"{prefix}{i}.{k}"] = v
    return out


def _unprefixed(d: dict[str, np.ndarray], prefix: str = "c") -> list[dict]:
    n = int(d["n_items"])
    items: list[dict] = [{} for _ in range(n)]
    for k, v in d.items():
        head, dot, name = k.partition(".")
        if not dot or not head.startswith(prefix) or not head[len(prefix):].isdigit():
            continue
        items[int(head[len(prefix):])][name] = v
    return items


def candidate_seed(seed: int, scene_id: int, im_id: int, index: int) -> int:
    """Deterministic per-candidate RANSAC seed, independent of scheduling order."""
    return int(np.random.SeedSequence([int(seed), int(scene_id), int(im_id), int(index)]).generate_state(1)[0])


def _run(ctx: NodeContext, key: str, stage: str, unit, deps, body) -> dict:
    """Common node skeleton: cache hit / upstream failure / run + store / failure record."""
    cache = ctx.cache
    if cache.has(key):
        meta = cache.meta(key)
        meta["ran"] = False
        return meta
    failed = _upstream_failure(key, stage, unit, deps)
    if failed is not None:
        return failed
    t0 = time.perf_counter()
    try:
        arrays, extra = body()
    except BopbenchError as exc:
        return _meta(key, stage, unit, ok=False, reason=_reason(exc), failed_stage=stage,
                     seconds=time.perf_counter() - t0, ran=True)
    except Exception as exc:  # a bug or backend crash in one unit must not stop the run
        return _meta(key, stage, unit, ok=False, reason=_reason(exc), failed_stage=stage,
                     seconds=time.perf_counter() - t0, ran=True,
                     traceback=traceback.format_exc(limit=6)[-2000:])
    meta = _meta(key, stage, unit, seconds=time.perf_counter() - t0, **extra)
    cache.put(key, arrays, meta)
    meta["ran"] = True
    return meta


# -- nodes ---------------------------------------------------------------------------------------

def ingestion_node(ctx: NodeContext, spec: NodeSpec) -> dict:
    """Candidate masks of one segmenter over every target image (value: candidates_to_arrays)."""
    def body():
        from bopbench.datasets.detections import read_detections

        ds = ctx.open_dataset()
        targets = ds.targets_bop19() if ctx.cfg.task == "localization" else ds.targets_bop24()
        dets = read_detections(spec.arg)
        cands = ctx.stages.candidate_masks({spec.unit: dets}, targets, ctx.cfg, ctx.cfg.task)
        n_images = max(len(cands), 1)
        return ctx.stages.candidates_to_arrays(cands), {"n_images": n_images,
                                                        "n_candidates": sum(len(c.candidates) for c in cands.values())}
    return _run(ctx, spec.key, "ingestion", spec.unit, (), body)


def query_caching_node(ctx: NodeContext, spec: NodeSpec) -> dict:
    """Query features of one object model (offline stage)."""
    obj_id = int(spec.unit)

    def body():
        ds = ctx.open_dataset()
        q = ctx.stages.query_features(ds.model(obj_id), ds.objects[obj_id], ctx.cfg)
        return ctx.stages.query_to_arrays(q), {}
    return _run(ctx, spec.key, "query_caching", obj_id, (), body)


def load_query(ctx: NodeContext, key: str):
    """Query features by cache key (memoised per process: content-addressed, immutable)."""
    return memo(("query", ctx.cache_root, key), lambda: ctx.stages.query_from_arrays(ctx.cache.arrays(key)))


def target_features_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """Target features of every candidate of one image; value = per-candidate arrays."""
    scene_id, im_id = spec.unit
    cand_key, query_keys = spec.ref("candidates"), spec.query_keys()

    def body():
        ds = ctx.open_dataset()
        cands = ctx.stages.image_candidates_from_arrays(ctx.cache.arrays(cand_key))
        if not cands.candidates:
            return _prefixed([]) | {"cand_index": np.zeros(0, np.int64)}, {"n_candidates": 0, "skipped": []}
        rgb = ds.rgb(scene_id, im_id)
        depth = ds.depth_mm(scene_id, im_id)
        K = ds.camera(scene_id, im_id).K
        items, kept, skipped = [], [], []
        for i, c in enumerate(cands.candidates):
            query = load_query(ctx, query_keys[str(c.obj_id)])
            try:
                tf = ctx.stages.target_features(rgb, depth, K, c, query, ctx.cfg)
            except Exception as exc:
                if not ctx.stages.is_candidate_error(exc):
                    raise
                skipped.append(f"candidate {i} (obj {c.obj_id}, {c.segmenter}): {_reason(exc)}")
                continue
            items.append(tf.to_arrays())
            kept.append(i)
        if not kept:
            raise DataError(f"scene {scene_id} image {im_id}: all {len(cands.candidates)} candidates failed; "
                            f"first: {skipped[0]}")
        return (_prefixed(items) | {"cand_index": np.array(kept, np.int64)},
                {"n_candidates": len(cands.candidates), "skipped": skipped})
    return _run(ctx, spec.key, "target_features", [int(scene_id), int(im_id)], deps, body)


def matching_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """Coarse pose (feature matching + RANSAC) of every candidate of one image."""
    scene_id, im_id = spec.unit
    cand_key, tf_key, query_keys = spec.ref("candidates"), spec.ref("target_features"), spec.query_keys()

    def body():
        cands = ctx.stages.image_candidates_from_arrays(ctx.cache.arrays(cand_key))
        tf_d = ctx.cache.arrays(tf_key)
        kept = [int(i) for i in tf_d["cand_index"]]
        out = []
        for i, tfa in zip(kept, _unprefixed(tf_d)):
            c = cands.candidates[i]
            tf = ctx.stages.target_from_arrays(tfa)
            q = load_query(ctx, query_keys[str(c.obj_id)])
            out.append(ctx.stages.coarse_pose(tf, q, ctx.cfg, candidate_seed(ctx.cfg.seed, scene_id, im_id, i)).to_arrays())
        return _prefixed(out) | {"cand_index": np.array(kept, np.int64)}, {}
    return _run(ctx, spec.key, "matching", [int(scene_id), int(im_id)], deps, body)


def refinement_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """ICP refinement and final score of every candidate of one image."""
    scene_id, im_id = spec.unit
    cand_key, tf_key, match_key = spec.ref("candidates"), spec.ref("target_features"), spec.ref("matching")
    query_keys = spec.query_keys()

    def body():
        cands = ctx.stages.image_candidates_from_arrays(ctx.cache.arrays(cand_key))
        tf_d, m_d = ctx.cache.arrays(tf_key), ctx.cache.arrays(match_key)
        kept = [int(i) for i in m_d["cand_index"]]
        out = []
        for i, tfa, ma in zip(kept, _unprefixed(tf_d), _unprefixed(m_d)):
            c = cands.candidates[i]
            q = load_query(ctx, query_keys[str(c.obj_id)])
            r = ctx.stages.refined_pose(ctx.stages.coarse_from_arrays(ma), ctx.stages.target_from_arrays(tfa), q,
                                        ctx.cfg, c)
            out.append(r.to_arrays())
        return _prefixed(out) | {"cand_index": np.array(kept, np.int64)}, {}
    return _run(ctx, spec.key, "refinement", [int(scene_id), int(im_id)], deps, body)


def nms_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """Final poses of one image: NMS per object; value = plain ``obj_id, score, R, t`` arrays."""
    scene_id, im_id = spec.unit
    cand_key, ref_key = spec.ref("candidates"), spec.ref("refinement")

    def body():
        cands = ctx.stages.image_candidates_from_arrays(ctx.cache.arrays(cand_key))
        r_d = ctx.cache.arrays(ref_key)
        kept = [int(i) for i in r_d["cand_index"]]
        by_obj: dict[int, list] = {}
        for i, ra in zip(kept, _unprefixed(r_d)):
            by_obj.setdefault(cands.candidates[i].obj_id, []).append(ctx.stages.refined_from_arrays(ra))
        obj_ids, scores, Rs, ts = [], [], [], []
        for obj_id in sorted(by_obj):
            n = cands.inst_count(obj_id)
            for pose in ctx.stages.final_poses(by_obj[obj_id], n, ctx.cfg, ctx.cfg.task):
                R, t, s = ctx.stages.pose_of(pose)
                obj_ids.append(obj_id)
                scores.append(s)
                Rs.append(R.reshape(3, 3))
                ts.append(t.reshape(3))
        arrays = {
            "obj_id": np.array(obj_ids, np.int64),
            "score": np.array(scores, np.float64),
            "R": np.array(Rs, np.float64).reshape(-1, 3, 3),
            "t": np.array(ts, np.float64).reshape(-1, 3),
        }
        return arrays, {"n_poses": len(obj_ids)}
    return _run(ctx, spec.key, "nms", [int(scene_id), int(im_id)], deps, body)
