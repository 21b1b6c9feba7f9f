"""DAG node functions: one per stage, each run on a Dask worker.

A node is called as ``node(ctx, spec, *upstream_meta)`` (:class:`NodeSpec`). It

1. returns the stored metadata at once if ``key`` is already in the cache (``ran=False``,
   ``cached=True``);
2. returns a failed record without running if an upstream node failed;
3. otherwise reads its inputs from the cache by key, calls the pure stage function from
   :class:`StageSet`, writes the value to the cache (npz, atomically, metadata last), and
   returns the metadata.

Only the metadata travels through the scheduler: ``{"key", "stage", "unit", "ok",
"reason", "ran", "seconds", ...}`` (a few hundred bytes), never the stage values.

Units: ingestion per segmenter, query caching per object, target features / matching /
refinement per candidate mask (keyed by the candidate's content, so ensembles that share a
mask share its nodes), NMS per image and ensemble.

Failures: a data error of one candidate (empty mask, no valid depth) is a cached result
(``skipped`` = the reason; downstream nodes of that candidate skip too, at no cost); the
image fails when every candidate was skipped (``image_failed``, cached: deterministic).
Any other error (a backend error, a bug) becomes ``ok=False`` with its ``reason`` and fails
the image; such nodes are not cached, so a rerun retries them.

Per-process memo tables hold the objects that are expensive to build and immutable:
opened datasets, feature backends, and query features (keyed by their content key, so they
can never go stale), plus a small LRU of decoded images and candidate entries.
"""
from __future__ import annotations

import collections
import dataclasses
import threading
import time
import traceback
from pathlib import Path

import numpy as np

from bopbench.core.errors import BopbenchError, CacheWriteError
from bopbench.pipelines.cache import Cache
from bopbench.pipelines.threads import pin_threads
from bopbench.stages.config import MethodConfig

_memo_lock = threading.Lock()
_memo: dict[tuple, object] = {}


_memo_building: dict[tuple, threading.Lock] = {}


def memo(key: tuple, build):
    """Per-process memo of immutable, expensive objects (datasets, backends, query features).

    Each value is built once: threads asking for the same key while it is being built wait for
    it (building a backend twice at once is wasteful, and not every constructor is thread-safe:
    one that swaps ``sys.stdout`` while another thread does the same can leave it swapped).
    """
    with _memo_lock:
        if key in _memo:
            return _memo[key]
        lock = _memo_building.setdefault(key, threading.Lock())
    with lock:
        with _memo_lock:
            if key in _memo:
                return _memo[key]
        value = build()
        with _memo_lock:
            _memo[key] = value
            _memo_building.pop(key, None)
        return value


_lru_lock = threading.Lock()
_lru: "collections.OrderedDict[tuple, object]" = collections.OrderedDict()
LRU_SIZE = 16


def lru(key: tuple, build):
    """A small per-process LRU of content-addressed values (candidates, decoded images)."""
    with _lru_lock:
        if key in _lru:
            _lru.move_to_end(key)
            return _lru[key]
    value = build()
    with _lru_lock:
        _lru[key] = value
        while len(_lru) > LRU_SIZE:
            _lru.popitem(last=False)
    return value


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
        models: the ``models_<variant>`` folder the method renders (None: the dataset's own).
    """

    bop_root: str
    dataset: str
    split: str
    cache_root: str
    cfg: MethodConfig
    stages: "StageSet"
    models: str | None = None

    @property
    def cache(self) -> Cache:
        return Cache(self.cache_root)

    def open_dataset(self):
        from bopbench.datasets.bop import BopDataset

        return memo(("dataset", self.bop_root, self.dataset, self.split, self.models),
                    lambda: BopDataset.open(Path(self.bop_root), self.dataset, self.split, models=self.models))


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
        from bopbench.stages.pose_estimation import candidate_target

        visual, geometric = self.backends(cfg)
        return candidate_target(rgb, depth_mm, K, candidate, query, cfg, visual, geometric)

    def target_from_arrays(self, d):
        from bopbench.stages.target_features import TargetFeatures

        return TargetFeatures.from_arrays(d)

    def coarse_pose(self, target, query, cfg: MethodConfig, seed: int, obj=None):
        from bopbench.stages.pose_estimation import candidate_coarse

        return candidate_coarse(target, query, cfg, seed, obj)  # obj: its ObjectInfo (symmetries)

    def coarse_from_arrays(self, d):
        from bopbench.stages.matching import CoarsePose

        return CoarsePose.from_arrays(d)

    def refined_pose(self, coarse, target, query, cfg: MethodConfig, candidate=None, obj=None, image=None,
                     mesh=None, mesh_key: str = ""):
        """``obj`` (ObjectInfo), ``image`` ((rgb, K)), ``mesh`` and its content key: for SAR and
        render-and-compare (``cfg.refinement.sar`` / ``render_compare``), unused otherwise."""
        from bopbench.stages.pose_estimation import candidate_refined

        return candidate_refined(coarse, target, query, cfg, candidate, lambda: self.backends(cfg)[0], obj, image,
                                 mesh, mesh_key)

    def refined_from_arrays(self, d):
        from bopbench.stages.refinement import RefinedPose

        return RefinedPose.from_arrays(d)

    def final_poses(self, refined: list, inst_count, cfg: MethodConfig, task: str) -> list:
        from bopbench.stages.pose_estimation import nms_rule

        return nms_rule(cfg, task)(refined, inst_count)

    def pose_of(self, refined) -> tuple[np.ndarray, np.ndarray, float]:
        """(R (3,3), t (3,) mm, score) of a refined pose."""
        return np.asarray(refined.R, float), np.asarray(refined.t, float), float(refined.s_final)

    def is_candidate_error(self, exc: BaseException) -> bool:
        """Errors that skip one candidate (bad/empty mask, no valid depth) instead of the image."""
        from bopbench.stages.pose_estimation import is_candidate_error

        return is_candidate_error(exc)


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


def _run(ctx: NodeContext, key: str, stage: str, unit, deps, body) -> dict:
    """Common node skeleton: cache hit / upstream failure / run + store / failure record."""
    pin_threads()
    cache = ctx.cache
    if cache.has(key):
        meta = cache.meta(key)
        meta["ran"] = False
        meta["cached"] = True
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
    try:
        if arrays is not None:
            cache.put_arrays(key, arrays)  # the value write counts as the node's time
        meta = _meta(key, stage, unit, seconds=time.perf_counter() - t0, **extra)
        cache.put(key, None, meta)  # metadata last: the commit point
    except CacheWriteError as exc:  # no space, read-only folder: this node fails, no entry is left
        cache.evict(key)
        return _meta(key, stage, unit, ok=False, reason=_reason(exc), failed_stage=stage,
                     seconds=time.perf_counter() - t0, ran=True)
    meta["ran"] = True
    return meta


# -- nodes ---------------------------------------------------------------------------------------

def ingestion_node(ctx: NodeContext, spec: NodeSpec) -> dict:
    """Candidate masks of one segmenter over every target image (value: candidates_to_arrays)."""
    def body():
        from bopbench.datasets.detections import read_detections

        ds = ctx.open_dataset()
        targets = ds.targets(ctx.cfg.task)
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


def load_candidates(ctx: NodeContext, key: str):
    """One image's candidates by cache key (content-addressed: a small per-process LRU)."""
    return lru(("candidates", ctx.cache_root, key),
               lambda: ctx.stages.image_candidates_from_arrays(ctx.cache.arrays(key)))


def load_image(ctx: NodeContext, scene_id: int, im_id: int):
    """``(rgb, depth_mm, K)`` of one image (a small per-process LRU: candidates of one image
    usually run one after the other)."""
    def build():
        ds = ctx.open_dataset()
        return ds.rgb(scene_id, im_id), ds.depth_mm(scene_id, im_id), ds.camera(scene_id, im_id).K
    return lru(("image", ctx.bop_root, ctx.dataset, ctx.split, int(scene_id), int(im_id)), build)


def _skipped_upstream(key: str, stage: str, unit, deps) -> dict | None:
    """A candidate skipped upstream (e.g. an empty mask) is skipped here too, at no cost."""
    for d in deps:
        if d.get("ok") and d.get("skipped"):
            return _meta(key, stage, unit, skipped=d["skipped"], cand=d.get("cand"))
    return None


def target_features_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """Target features of one candidate mask (``spec.arg`` = its index in the candidates entry).

    A data error of this candidate alone (empty mask, no valid depth) is a result, not a
    failure: the entry is cached with ``skipped`` = the reason and no value.
    """
    scene_id, im_id = spec.unit
    cand_key, index = spec.ref("candidates"), int(spec.arg)
    unit = [int(scene_id), int(im_id)]

    def body():
        c = load_candidates(ctx, cand_key).candidates[index]
        rgb, depth, K = load_image(ctx, scene_id, im_id)
        query = load_query(ctx, spec.query_keys()[str(c.obj_id)])
        cand = f"obj {c.obj_id}, {c.segmenter} #{c.det_index}"
        try:
            tf = ctx.stages.target_features(rgb, depth, K, c, query, ctx.cfg)
        except Exception as exc:
            if not ctx.stages.is_candidate_error(exc):
                raise
            return None, {"skipped": f"{_reason(exc)} [candidate {cand}]", "cand": cand}
        return tf.to_arrays(), {"cand": cand}
    return _run(ctx, spec.key, "target_features", unit, deps, body)


def _candidate_target_query(ctx: NodeContext, spec: NodeSpec):
    """The candidate of a per-candidate node, its cached target features and its object's query."""
    c = load_candidates(ctx, spec.ref("candidates")).candidates[int(spec.arg)]
    tf = ctx.stages.target_from_arrays(ctx.cache.arrays(spec.ref("target_features")))
    return c, tf, load_query(ctx, spec.query_keys()[str(c.obj_id)])


def matching_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """Coarse pose (feature matching + RANSAC) of one candidate."""
    unit = [int(u) for u in spec.unit]
    skipped = _skipped_upstream(spec.key, "matching", unit, deps)
    if skipped is not None:
        return skipped

    def body():
        c, tf, q = _candidate_target_query(ctx, spec)
        from bopbench.stages.pose_estimation import candidate_seed

        seed = candidate_seed(ctx.cfg.seed, spec.ref("candidate"))
        obj = ctx.open_dataset().objects[c.obj_id]  # its symmetries (in the query key)
        return ctx.stages.coarse_pose(tf, q, ctx.cfg, seed, obj).to_arrays(), {"seed": seed}
    return _run(ctx, spec.key, "matching", unit, deps, body)


def refinement_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """ICP refinement and final score of one candidate."""
    unit = [int(u) for u in spec.unit]
    skipped = _skipped_upstream(spec.key, "refinement", unit, deps)
    if skipped is not None:
        return skipped

    def body():
        c, tf, q = _candidate_target_query(ctx, spec)
        coarse = ctx.stages.coarse_from_arrays(ctx.cache.arrays(spec.ref("matching")))
        r = ctx.cfg.refinement
        kw = {}
        if r.sar or r.render_compare:  # the image (in the target features' key), the model (in the query's)
            ds = ctx.open_dataset()
            qkey = spec.query_keys()[str(c.obj_id)]
            kw = dict(obj=ds.objects[c.obj_id], mesh_key=qkey,
                      mesh=memo(("mesh", qkey), lambda: ds.model(c.obj_id)))
            if r.render_compare:
                rgb, _, K = load_image(ctx, *spec.unit)
                kw["image"] = (rgb, K)
        return ctx.stages.refined_pose(coarse, tf, q, ctx.cfg, c, **kw).to_arrays(), {}
    return _run(ctx, spec.key, "refinement", unit, deps, body)


def nms_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """Final poses of one image of one ensemble: NMS per object over its candidates' poses.

    ``deps`` are the refinement metadata of the image's candidates (in the candidates
    entry's order; ``spec.refs`` names their keys ``refinement:<index>``). Value = plain
    ``obj_id, score, R, t`` arrays. When the image has candidates but every one was skipped,
    the image fails (``image_failed`` = why); that outcome is deterministic and cached.
    """
    scene_id, im_id = spec.unit
    unit = [int(scene_id), int(im_id)]
    cand_key = spec.ref("candidates")

    def body():
        cands = load_candidates(ctx, cand_key)
        refs = [(int(name.split(":")[1]), k) for name, k in spec.refs if name.startswith("refinement:")]
        by_obj: dict[int, list] = {}
        skipped = []
        for (i, k), d in zip(refs, deps):
            if d.get("skipped"):
                skipped.append(d["skipped"])
                continue
            by_obj.setdefault(cands.candidates[i].obj_id, []).append(ctx.stages.refined_from_arrays(ctx.cache.arrays(k)))
        from bopbench.stages.pose_estimation import image_final_poses

        obj_ids, scores, Rs, ts = [], [], [], []
        nms = lambda poses, n: ctx.stages.final_poses(poses, n, ctx.cfg, ctx.cfg.task)  # noqa: E731
        for obj_id, pose in image_final_poses(by_obj, cands.inst_count, nms):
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
        extra = {"n_poses": len(obj_ids), "n_candidates": len(refs), "skipped": skipped}
        if refs and len(skipped) == len(refs):
            extra["image_failed"] = f"all {len(refs)} candidates skipped; first: {skipped[0]}"
        return arrays, extra
    return _run(ctx, spec.key, "nms", unit, deps, body)
