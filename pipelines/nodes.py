"""The generic DAG node runner: every stage declaration (:mod:`bopbench.stages.stage_registry`) becomes
nodes run by :func:`run_node` on a Dask worker.

A node is called as ``run_node(ctx, spec, *upstream_meta)`` (:class:`NodeSpec` names its stage). It

1. returns the skipped record at once if an upstream node skipped its candidate (per-candidate stages);
2. returns the stored metadata at once if ``key`` is already in the cache (``ran=False``,
   ``cached=True``);
3. returns a failed record without running if an upstream node failed;
4. otherwise loads the stage's named inputs (:class:`NodeInputs`: upstream results from the cache by
   key, the image, the candidate, the object's query, model and backends), calls the declaration's
   function (:func:`~bopbench.stages.stage_registry.call_stage`), writes the typed result's arrays to
   the cache (npz, atomically, metadata last), and returns the metadata.

Only the metadata travels through the scheduler: ``{"key", "stage", "unit", "ok",
"reason", "ran", "seconds", ...}`` (a few hundred bytes), never the stage values.

Units: ingestion per segmenter, query caching per object, target features / matching /
refinement per candidate mask (keyed by the candidate's content, so ensembles that share a
mask share its nodes), NMS per image and ensemble.

Failures: a data error of one candidate (empty mask, no valid depth) in a stage declared ``skips`` is a
cached result (``skipped`` = the reason; downstream nodes of that candidate skip too, at no cost); an
image stage fails its image when every candidate was skipped (``image_failed``, cached: deterministic).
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


from bopbench.core.errors import BopbenchError, CacheWriteError
from bopbench.pipelines.cache import Cache
from bopbench.pipelines.threads import pin_threads
from bopbench.stages.config import MethodConfig
from bopbench.stages.stage_registry import Registry, Skipped, StageSpec, call_stage, error_reason, node_meta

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
        arg: a free string argument (the detection file path of an ingestion node; a candidate's index
            in the candidates entry).
        stage: the name of the node's stage (its declaration in ``NodeContext.registry``).
    """

    key: str
    unit: object
    refs: tuple = ()
    query: tuple = ()
    arg: str = ""
    stage: str = ""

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
        registry: the stage declarations (tests may substitute their own).
        models: the ``models_<variant>`` folder the method renders (None: the dataset's own).
    """

    bop_root: str
    dataset: str
    split: str
    cache_root: str
    cfg: MethodConfig
    registry: Registry
    models: str | None = None

    @property
    def cache(self) -> Cache:
        return Cache(self.cache_root)

    def open_dataset(self):
        from bopbench.datasets.bop import BopDataset

        return memo(("dataset", self.bop_root, self.dataset, self.split, self.models),
                    lambda: BopDataset.open(Path(self.bop_root), self.dataset, self.split, models=self.models))

    def backends(self):
        """(visual, geometric) backends for ``cfg.backends``, built once per process."""
        from bopbench.stages.backends import get_geometric, get_visual

        b = self.cfg.backends
        return memo(("backends", b), lambda: (get_visual(b.visual, cfg=b), get_geometric(b.geometric, cfg=b)))


# -- helpers -----------------------------------------------------------------------------------

def _meta(key: str, stage: str, unit: object, **kw) -> dict:
    out = {"key": key, "stage": stage, "unit": unit, "ok": True, "reason": "", "ran": False, "seconds": 0.0}
    out.update(kw)
    return out


def _upstream_failure(key, stage, unit, deps) -> dict | None:
    for d in deps:
        if not d.get("ok", False):
            return _meta(key, stage, unit, ok=False, reason=d.get("reason", "upstream failed"),
                         failed_stage=d.get("failed_stage", d.get("stage")))
    return None


def _skipped_upstream(key: str, stage: str, unit, deps) -> dict | None:
    """A candidate skipped upstream (e.g. an empty mask) is skipped here too, at no cost."""
    for d in deps:
        if d.get("ok") and d.get("skipped"):
            return _meta(key, stage, unit, skipped=d["skipped"], cand=d.get("cand"))
    return None


def _failed(key, stage, unit, exc: BaseException, t0: float, with_traceback: bool = False) -> dict:
    extra = {"traceback": traceback.format_exc(limit=6)[-2000:]} if with_traceback else {}
    return _meta(key, stage, unit, ok=False, reason=error_reason(exc), failed_stage=stage,
                 seconds=time.perf_counter() - t0, ran=True, **extra)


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
        return _failed(key, stage, unit, exc, t0)
    except Exception as exc:  # a bug or backend crash in one unit must not stop the run
        return _failed(key, stage, unit, exc, t0, with_traceback=True)
    try:
        if arrays is not None:
            cache.put_arrays(key, arrays)  # the value write counts as the node's time
        meta = _meta(key, stage, unit, seconds=time.perf_counter() - t0, **extra)
        cache.put(key, None, meta)  # metadata last: the commit point
    except CacheWriteError as exc:  # no space, read-only folder: this node fails, no entry is left
        cache.evict(key)
        return _failed(key, stage, unit, exc, t0)
    meta["ran"] = True
    return meta


# -- loading a node's named inputs ----------------------------------------------------------------

def load_query(ctx: NodeContext, key: str):
    """Query features by cache key (memoised per process: content-addressed, immutable)."""
    decode = ctx.registry.spec("query_caching").result.from_arrays
    return memo(("query", ctx.cache_root, key), lambda: decode(ctx.cache.arrays(key)))


def load_candidates(ctx: NodeContext, key: str):
    """One image's candidates by cache key (content-addressed: a small per-process LRU)."""
    decode = ctx.registry.spec("candidates").result.from_arrays
    return lru(("candidates", ctx.cache_root, key), lambda: decode(ctx.cache.arrays(key)))


def load_image(ctx: NodeContext, scene_id: int, im_id: int):
    """``(rgb, depth_mm, K)`` of one image (a small per-process LRU: candidates of one image
    usually run one after the other)."""
    def build():
        ds = ctx.open_dataset()
        return ds.rgb(scene_id, im_id), ds.depth_mm(scene_id, im_id), ds.camera(scene_id, im_id).K
    return lru(("image", ctx.bop_root, ctx.dataset, ctx.split, int(scene_id), int(im_id)), build)


class NodeInputs:
    """The named inputs of one node (see :mod:`bopbench.stages.stage_registry`), loaded on demand.

    ``recorded`` holds what the node's metadata keeps of them (the candidate's provenance, its seed).
    """

    def __init__(self, ctx: NodeContext, spec: NodeSpec, deps: tuple):
        self.ctx, self.spec, self.deps = ctx, spec, deps
        self.recorded: dict = {}

    def get(self, name: str):
        loader = getattr(self, "_" + name, None)
        if loader is not None:
            return loader()
        return self._upstream(name)

    # the run's own
    def _cfg(self):
        return self.ctx.cfg

    def _visual(self):
        return self.ctx.backends()[0]

    def _geometric(self):
        return self.ctx.backends()[1]

    # ingestion
    def _segmenter(self):
        return self.spec.unit

    def _segmenter_detections(self):
        from bopbench.datasets.detections import read_detections

        return read_detections(self.spec.arg)

    def _targets(self):
        return self.ctx.open_dataset().targets(self.ctx.cfg.task)

    # the image and the candidate
    def _candidates(self):
        return load_candidates(self.ctx, self.spec.ref("candidates"))

    def _candidate(self):
        c = self._candidates().candidates[int(self.spec.arg)]
        self.recorded["cand"] = f"obj {c.obj_id}, {c.segmenter} #{c.det_index}"
        return c

    def _image(self):
        return load_image(self.ctx, *self.spec.unit)

    def _image_rgb(self):
        return self._image()[0]

    def _depth_mm(self):
        return self._image()[1]

    def _K(self):
        return self._image()[2]

    def _seed(self):
        from bopbench.stages.pose_estimation import candidate_seed

        self.recorded["seed"] = seed = candidate_seed(self.ctx.cfg.seed, self.spec.ref("candidate"))
        return seed

    # the object: of the node (query caching) or of the candidate
    def _obj_id(self) -> int:
        return int(self.spec.unit) if self.spec.stage == "query_caching" else int(self._candidate().obj_id)

    def _mesh_key(self) -> str:
        return self.spec.key if self.spec.stage == "query_caching" else self.spec.query_keys()[str(self._obj_id())]

    def _query(self):
        return load_query(self.ctx, self._mesh_key())

    def _obj(self):
        return self.ctx.open_dataset().objects[self._obj_id()]

    def _mesh(self):
        ds, obj_id = self.ctx.open_dataset(), self._obj_id()
        return memo(("mesh", self._mesh_key()), lambda: ds.model(obj_id))

    def _upstream(self, name: str):
        """An upstream stage's result: by its key (per-candidate), or the list over the image's candidates."""
        decode = self.ctx.registry.spec(name).result.from_arrays
        refs = dict(self.spec.refs)
        if name in refs:
            return decode(self.ctx.cache.arrays(refs[name]))
        dep_refs = [k for n, k in self.spec.refs if ":" in n]  # in the order of the node's deps
        skipped = {k for k, d in zip(dep_refs, self.deps) if d.get("skipped")}
        return [None if k in skipped else decode(self.ctx.cache.arrays(k))
                for n, k in self.spec.refs if n.startswith(name + ":")]


# -- the node ------------------------------------------------------------------------------------

def _unit(stage: StageSpec, spec: NodeSpec):
    if stage.info.unit in ("candidate", "image"):
        return [int(u) for u in spec.unit]
    return int(spec.unit) if stage.info.unit == "object" else spec.unit


def _image_outcome(deps: tuple) -> dict:
    """An image stage's record of its candidates: how many, which were skipped, whether all were."""
    skipped = [d["skipped"] for d in deps if d.get("skipped")]
    out = {"n_candidates": len(deps), "skipped": skipped}
    if deps and len(skipped) == len(deps):
        out["image_failed"] = f"all {len(deps)} candidates skipped; first: {skipped[0]}"
    return out


def run_node(ctx: NodeContext, spec: NodeSpec, *deps: dict) -> dict:
    """One node of any stage: load its named inputs, call its declared function, store its typed result."""
    stage = ctx.registry.spec(spec.stage)
    unit = _unit(stage, spec)
    if stage.info.unit == "candidate":
        skipped = _skipped_upstream(spec.key, stage.name, unit, deps)
        if skipped is not None:
            return skipped

    def body():
        inputs = NodeInputs(ctx, spec, deps)
        value = call_stage(stage, inputs.get, ctx.cfg)
        if isinstance(value, Skipped):
            cand = inputs.recorded.get("cand", "")
            return None, {"skipped": f"{value.reason} [candidate {cand}]", "cand": cand}
        extra = {**inputs.recorded, **node_meta(value)}
        if stage.info.unit == "image":
            extra.update(_image_outcome(deps))
        return value.to_arrays(), extra
    return _run(ctx, spec.key, stage.name, unit, deps, body)
