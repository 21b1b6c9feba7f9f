"""The driver of one invocation: dataset × ensembles × one config → CSVs, evaluation, tracking.

:func:`run_benchmark` is what ``bopbench run`` and ``bopbench bench`` call:

1. resolve the detection file of every segmenter of every ensemble;
2. ingestion graph (a node per segmenter) → per image and ensemble, the ``candidates`` stage (the
   union of its segmenters' candidates, declared in the registry) is stored as a content-addressed
   ``candidates-<digest>`` entry;
3. query-caching graph (a node per object that has candidates);
4. online graph (per candidate mask: target features → matching → refinement; per image
   and ensemble: NMS) for all ensembles at once (nodes with the same key are shared);
5. per ensemble: the BOP results CSV (``time`` = segmentation + pose seconds of the image)
   is written first, then the evaluation (:func:`bopbench.evaluation.scoring.score_estimates`), then
   the MLflow child run (a tracking failure is reported and loses nothing).

The stages are the declarations of ``RunOptions.registry``; the output files are written by
:mod:`bopbench.pipelines.outputs` (their layout there and in :mod:`bopbench.core.run_record`); the
argument parsing and the printed tables are the CLI's (:mod:`bopbench.pipelines.cli_text`, re-exported here).
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from bopbench.core.errors import ConfigError, DataError
from bopbench.pipelines import dag, interrupts
from bopbench.pipelines.cache import Cache
from bopbench.pipelines.cli_text import (MAX_ENSEMBLE_SEGMENTERS, every_ensemble, failure_summary,  # noqa: F401
                                         parse_ensembles, results_table)
from bopbench.pipelines.gpu_resources import gpu_resources
from bopbench.pipelines.nodes import NodeContext
from bopbench.pipelines.outputs import (ensemble_dir, ensemble_label, results_method,  # noqa: F401
                                        write_ensemble_files, write_evaluation)
from bopbench.pipelines.preflight import check_run_options
from bopbench.pipelines.provenance import write_provenance
from bopbench.pipelines.registry import REGISTRY, Registry
from bopbench.pipelines.scheduling import Executor
from bopbench.evaluation.scoring import score_estimates, score_metrics  # noqa: F401  (score_metrics: re-export)
from bopbench.stages.config import MethodConfig
from bopbench.stages.stage_registry import call_stage

from bopbench.core.run_record import MATCHES_FILE  # noqa: E402,F401  (the run record owns the file names)


@dataclasses.dataclass
class RunOptions:
    """Everything one invocation needs (see ``bopbench run --help``)."""

    dataset: str
    bop_root: Path
    ensembles: list[tuple[str, ...]]
    cfg: MethodConfig
    out_dir: Path = Path("out")
    cache_dir: Path = Path(".bopbench-cache")
    config_label: str | None = None
    detections: dict[str, Path] = dataclasses.field(default_factory=dict)
    limit_images: int | None = None
    split: str | None = None
    models: str | None = None  # models_<variant> the method renders (T-LESS "reconst"); None: the dataset's
    metrics: tuple[str, ...] = ("vsd", "mssd", "mspd")
    evaluate: bool = True
    bootstrap: int = 1000  # resamples of the images for the score intervals (0: none)
    bootstrap_seed: int = 0
    ci_level: float = 0.95
    track: bool = True
    tracking_uri: str | None = None
    experiment: str = "bopbench"
    workers: int | None = None
    scheduler: str | None = None
    threads: int | None = None
    progress: bool = True
    run_name: str | None = None
    registry: Registry = REGISTRY  # the stage declarations (tests may add one: Registry.with_stage / replacing)
    executor: object | None = None  # a shared executor (several datasets in one DAG: pipelines.leaderboard)


@dataclasses.dataclass
class EnsembleResult:
    """The outcome of one ensemble (one child run)."""

    ensemble: tuple[str, ...]
    label: str
    out_dir: Path
    csv_path: Path
    n_images: int
    n_estimates: int
    failed: dict[tuple[int, int], str]
    skipped_candidates: int
    evaluation: dict | None
    metrics: dict[str, float]
    image_times: dict[tuple[int, int], float]
    run_id: str | None = None
    errors: list[str] = dataclasses.field(default_factory=list)
    image_keys: dict = dataclasses.field(default_factory=dict, repr=False)  # image → dag.ImageKeys | failure

    def node_keys(self, stage: str) -> set[str]:
        """The keys of this ensemble's nodes of one online stage (over its images)."""
        return {k for ik in self.image_keys.values() if not isinstance(ik, str) for k in ik.online()[stage]}


@dataclasses.dataclass
class RunResult:
    """The outcome of one invocation."""

    results: list[EnsembleResult]
    metas: dict[str, dict]  # every node's metadata, by key
    wall_seconds: dict[str, float]  # per phase: ingestion, query_caching, online
    parent_run_id: str | None = None
    tracking_error: str | None = None
    eval_skipped: str | None = None  # why no ensemble was evaluated (a split without GT), None otherwise

    @property
    def ran(self) -> dict[str, list[str]]:
        """Stage → keys of the nodes that actually computed in this invocation."""
        out: dict[str, list[str]] = {}
        for k, m in self.metas.items():
            if m.get("ran") and m.get("ok"):
                out.setdefault(m["stage"], []).append(k)
        return out

    @property
    def n_failed(self) -> int:
        return sum(len(r.failed) for r in self.results)


def check_result_names(opts: "RunOptions") -> None:
    """ConfigError, before anything runs, for a config or segmenter name that the results file
    name ``<config>-<ensemble>_<dataset>-<split>.csv`` cannot carry (the toolkit's
    ``parse_result_filename`` would misread an ``_`` or ``.`` in it)."""
    from bopbench.datasets.results import check_name_part, results_filename

    check_name_part(opts.config_label or opts.cfg.name, "config name")
    for s in sorted({s for e in opts.ensembles for s in e}):
        check_name_part(s, "segmenter name")
    if opts.ensembles:  # the dataset part too
        results_filename(results_method(opts.config_label or opts.cfg.name, opts.ensembles[0]), opts.dataset)


def find_detections(ds, segmenter: str, explicit: dict[str, Path], cache_dir: Path | str | None = None) -> Path:
    """The default-detections file of ``segmenter`` for ``ds`` (explicit paths win; several
    matching files are an error listing them, see ``BopDataset.default_detections``). The reserved
    name ``gt`` is the GT oracle (:mod:`bopbench.datasets.oracle`), written under ``cache_dir``."""
    if segmenter in explicit:
        p = Path(explicit[segmenter])
        if not p.is_file():
            raise DataError(f"--detections {segmenter}={p}: file not found")
        return p
    from bopbench.datasets.oracle import ORACLE_SEGMENTER, oracle_detections_file

    if segmenter == ORACLE_SEGMENTER and cache_dir is not None:
        return oracle_detections_file(ds, cache_dir)
    try:
        return ds.default_detections(segmenter)
    except DataError as first:
        raise DataError(f"{first} — put the BOP default detections there (https://bop.felk.cvut.cz/datasets/, "
                        f"'default detections'), or pass --detections {segmenter}=PATH") from None


def check_config(cfg: MethodConfig) -> None:
    """Stop a run at once (ConfigError) when its config cannot work: the target features must
    be made as the query features were (same ``vis_rotations`` and ``photometric``), or every candidate would be
    skipped and every image left empty."""
    if int(cfg.query.vis_rotations) != int(cfg.target.vis_rotations):
        raise ConfigError(f"query.vis_rotations = {cfg.query.vis_rotations} but target.vis_rotations = "
                          f"{cfg.target.vis_rotations}: the target features must be averaged over the same "
                          f"rotations as the query's (set both, e.g. --set query.vis_rotations=4 "
                          f"target.vis_rotations=4)")
    if cfg.query.photometric != cfg.target.photometric:
        raise ConfigError(f"query.photometric = {cfg.query.photometric!r} but target.photometric = "
                          f"{cfg.target.photometric!r}: the target crops must be normalised as the query's views "
                          f"(set both, e.g. --set query.photometric=standardize target.photometric=standardize)")


def _selected_images(all_images: list[tuple[int, int]], limit: int | None) -> list[tuple[int, int]]:
    images = sorted(all_images)
    if limit is not None:  # >= 1 (preflight.check_run_options)
        images = images[:limit]
    return images


SPREAD_STATS = ("p50", "p90", "max")


def time_spread(seconds) -> dict[str, float]:
    """``{"mean", "p50", "p90", "max"}`` of per-image seconds (NaN-free; empty: all 0)."""
    v = np.asarray(list(seconds), dtype=np.float64)
    if len(v) == 0:
        return {"mean": 0.0, "p50": 0.0, "p90": 0.0, "max": 0.0}
    return {"mean": float(v.mean()), "p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)),
            "max": float(v.max())}


def run_benchmark(opts: RunOptions, tracker=None) -> RunResult:
    """Run every ensemble of ``opts`` on one dataset with one config (see the module doc).

    Tracking (``opts.track``): without ``tracker`` this run opens its own parent run at once and
    ends it FINISHED, FAILED or KILLED (the reason in a tag) however it ends; with one (a
    :class:`~bopbench.pipelines.tracking.Tracker` of a bench of several configs) its child runs
    go under that parent, which the caller ends.
    """
    import contextlib

    check_result_names(opts)
    check_run_options(opts)
    if tracker is None and opts.track:
        from bopbench.pipelines.tracking import Tracker

        tracker = Tracker.for_run(opts, opts.config_label or opts.cfg.name)
        lifecycle = tracker  # ends the parent (and open children) whatever happens below
    else:
        lifecycle = contextlib.nullcontext()
    with lifecycle:
        return _run_benchmark(opts, tracker if opts.track else None)


@dataclasses.dataclass(frozen=True)
class _Candidates:
    """The candidates entries of every (ensemble, image): keys, their objects and candidates, seg times."""

    keys: dict  # ensemble → {image: candidates key}
    objs: dict  # candidates key → obj_ids
    lists: dict  # candidates key → candidates
    seg_times: dict  # (ensemble, image) → segmentation seconds (-1: unknown)


def _ensemble_candidates(opts: RunOptions, ds, cache: Cache, per_seg: dict, images, tracker,
                         label_cfg: str) -> _Candidates:
    """Per ensemble and image, the union of its segmenters' candidates, stored as a content-addressed
    ``candidates`` entry (each ensemble's child run opens here, when its ensemble starts)."""
    cand_keys: dict[tuple, dict[tuple[int, int], str]] = {}
    cand_objs: dict[str, set[int]] = {}
    cand_lists: dict[str, tuple] = {}
    seg_times: dict = {}
    union = opts.registry.spec("candidates")  # keyed by its content: computed here, stored by content key
    for ens in opts.ensembles:
        if tracker:  # the child run starts with its ensemble
            tracker.open_child(*_child_run(opts, ds, ens, label_cfg))
        cand_keys[ens] = {}
        for im in images:
            u = call_stage(union, {"ingestion": [per_seg[s][im] for s in ens], "cfg": opts.cfg}.__getitem__, opts.cfg)
            arrays = u.to_arrays()
            # the key covers what the online stages read (the masks, objects, counts),
            # not the segmentation times, which only enter the CSV's time column
            content = {n: a for n, a in arrays.items() if not n.startswith("seg_time")}
            k = dag.key_for("candidates", opts.cfg, [dag.arrays_digest(content)], registry=opts.registry)
            if not cache.has(k):
                cache.put(k, arrays, {"key": k, "stage": "candidates", "unit": list(im), "ok": True})
            cand_keys[ens][im] = k
            cand_objs[k] = {c.obj_id for c in u.candidates}
            cand_lists[k] = u.candidates
            seg_times[(ens, im)] = u.seg_time
    return _Candidates(cand_keys, cand_objs, cand_lists, seg_times)


def _online_graph(opts: RunOptions, ctx: NodeContext, ds, images, cands: _Candidates, q_keys: dict,
                  q_failed: dict) -> tuple[dict, dict]:
    """``(graph, {ensemble: {image: ImageKeys | why it failed}})``: the online nodes of every
    ensemble (nodes with the same key are one); an image whose files or query caching failed
    gets its reason instead of keys."""
    digests, bad_images = {}, {}
    for im in images:  # a missing rgb/depth file fails its image, not the run
        try:
            digests[im] = dag.image_digest(ds, *im)
        except DataError as exc:
            bad_images[im] = f"image: {exc}"
    graph: dict = {}
    img_keys: dict[tuple, dict[tuple[int, int], dag.ImageKeys | str]] = {}
    for ens in opts.ensembles:
        img_keys[ens] = {}
        for im in images:
            if im in bad_images:
                img_keys[ens][im] = bad_images[im]
                continue
            ck = cands.keys[ens][im]
            objs = sorted(cands.objs[ck])
            bad_q = [o for o in objs if o in q_failed]
            if bad_q:
                img_keys[ens][im] = f"query_caching of obj {bad_q[0]} failed: {q_failed[bad_q[0]]}"
                continue
            qk = {o: q_keys[o] for o in objs}
            ik = dag.image_keys(opts.cfg, im, digests[im], ck, cands.lists[ck], qk, opts.registry)
            dag.add_image_nodes(graph, ctx, ik, qk, opts.registry)
            img_keys[ens][im] = ik
    return graph, img_keys


def _run_benchmark(opts: RunOptions, tracker) -> RunResult:
    from bopbench.datasets.bop import BopDataset

    cfg = opts.cfg
    label_cfg = opts.config_label or cfg.name
    check_config(cfg)
    ds = BopDataset.open(Path(opts.bop_root), opts.dataset, opts.split, models=opts.models)
    cache = Cache(opts.cache_dir)
    ctx = NodeContext(str(Path(opts.bop_root).resolve()), ds.name, ds.split, str(Path(opts.cache_dir).resolve()),
                      cfg, opts.registry, models=opts.models)
    segmenters = sorted({s for e in opts.ensembles for s in e})
    det_paths = {s: find_detections(ds, s, opts.detections, opts.cache_dir) for s in segmenters}
    metas: dict[str, dict] = {}
    wall: dict[str, float] = {}

    with opts.executor or Executor(workers=opts.workers, scheduler=opts.scheduler, threads=opts.threads,
                                   progress=opts.progress, on_node=tracker.progress if tracker else None,
                                   resources=gpu_resources(cfg, opts.registry)) as ex:
        # 1. ingestion
        g, ing_keys = dag.ingestion_graph(ctx, ds, det_paths)
        t0 = time.perf_counter()
        metas.update(ex.run(g))
        wall["ingestion"] = time.perf_counter() - t0
        bad = [f"{s}: {metas[k]['reason']}" for s, k in ing_keys.items() if not metas[k]["ok"]]
        if bad:
            raise DataError("segmentation ingestion failed: " + "; ".join(bad))
        decode = opts.registry.spec("ingestion").result.from_arrays
        per_seg = {s: decode(cache.arrays(k)).by_image for s, k in ing_keys.items()}
        all_images = sorted({im for c in per_seg.values() for im in c})
        images = _selected_images(all_images, opts.limit_images)

        # 2. candidates per (ensemble, image), content-addressed
        cands = _ensemble_candidates(opts, ds, cache, per_seg, images, tracker, label_cfg)

        # 3. query caching
        needed = sorted({o for objs in cands.objs.values() for o in objs})
        g, q_keys = dag.query_graph(ctx, ds, needed)
        t0 = time.perf_counter()
        metas.update(ex.run(g))
        wall["query_caching"] = time.perf_counter() - t0
        q_failed = {o: metas[k]["reason"] for o, k in q_keys.items() if not metas[k]["ok"]}

        # 4. online
        graph, img_keys = _online_graph(opts, ctx, ds, images, cands, q_keys, q_failed)
        t0 = time.perf_counter()
        metas.update(ex.run(graph))
        wall["online"] = time.perf_counter() - t0

    # 5. per ensemble: CSV first, then evaluation (where the split has GT), then tracking
    no_gt = ds.no_gt_reason() if opts.evaluate else None
    results = []
    ran = _Ran(opts, ds, cache, images, len(all_images), ing_keys, q_keys, cands.seg_times, metas, wall, label_cfg)
    gt_coco: dict = {}
    for ens in opts.ensembles:
        r = _collect(ran, ens, img_keys[ens], evaluate=opts.evaluate and no_gt is None)
        results.append(r)
        by_image = {im: cands.lists[cands.keys[ens][im]] for im in images}
        r.metrics.update(write_provenance(r, cache, opts.registry, by_image))  # which segmenter gave each pose
        _score_masks(r, by_image, ds, opts, gt_coco)
        if tracker:  # a tracking failure is recorded; the CSVs and JSONs are on disk already
            from bopbench.pipelines.tracking import child_artifacts

            r.run_id = tracker.finish_child(_child_run(opts, ds, ens, label_cfg)[0], r.metrics, child_artifacts(r),
                                            tags={"n_failed_images": str(len(r.failed))})
    run = RunResult(results, metas, wall, eval_skipped=no_gt)
    if tracker:
        tracker.add_totals({"failed_images": run.n_failed, "n_children": len(results),
                            **{f"wall_seconds_{k}": v for k, v in wall.items()}})
        run.parent_run_id, run.tracking_error = tracker.parent_run_id, tracker.error
    return run


def _score_masks(r: EnsembleResult, cands_by_image: dict, ds, opts: RunOptions, gt_coco: dict) -> None:
    """An evaluated ensemble's masks scored as well (BOP22 segmentation AP, :mod:`.mask_scores`); the
    scenes' COCO GT is made once per run (``gt_coco`` holds it) and cached beside the nodes."""
    if r.evaluation is None:
        return
    from bopbench.datasets.coco_gt import targets_gt_coco
    from bopbench.evaluation.coco_masks import SEG_BOOTSTRAP
    from bopbench.pipelines.mask_scores import score_masks_into

    if "gt" not in gt_coco:
        gt_coco["gt"] = targets_gt_coco(ds, opts.cache_dir)
    score_masks_into(ds, r, cands_by_image, gt_coco["gt"], SEG_BOOTSTRAP if opts.bootstrap else 0, opts.bootstrap_seed,
                     Cache(opts.cache_dir), opts.registry)  # the stages' records: the loss classes


def _child_run(opts, ds, ens, label_cfg) -> tuple[str, str, dict, dict]:
    """``(key, run name, tags, params)`` of the child run of one ensemble."""
    from bopbench.pipelines.tracking import run_params

    label = ensemble_label(ens)
    tags = {"dataset": ds.name, "ensemble": label, "config": label_cfg, "task": opts.cfg.task}
    return f"{label_cfg}/{label}", f"{ds.name}-{label}-{label_cfg}", tags, run_params(opts, opts.cfg, label)


@dataclasses.dataclass(frozen=True)
class _Ran:
    """What the driver holds once the graphs ran: every ensemble's results are collected from it."""

    opts: RunOptions
    ds: object
    cache: Cache
    images: list  # the bench's images
    n_all: int  # how many images the dataset has
    ing_keys: dict  # segmenter → ingestion key
    q_keys: dict  # obj_id → query caching key
    seg_times: dict  # (ensemble, image) → segmentation seconds (-1: unknown)
    metas: dict  # key → node metadata
    wall: dict  # phase → wall seconds
    label_cfg: str


@dataclasses.dataclass
class _Tally:
    """One ensemble's outcome over its images, summed from the node metadata."""

    online: list  # the online stages, in registry order
    failed: dict = dataclasses.field(default_factory=dict)
    estimates: list = dataclasses.field(default_factory=list)
    times: dict = dataclasses.field(default_factory=dict)  # image → seconds (segmentation + pose)
    stage_sec: dict = dataclasses.field(default_factory=dict)
    img_stage_sec: dict = dataclasses.field(default_factory=dict)  # stage → per image seconds, for the spread
    skipped: int = 0
    hits: int = 0
    misses: int = 0
    used_q: set = dataclasses.field(default_factory=set)

    def __post_init__(self):
        self.stage_sec = {s: 0.0 for s in self.online}
        self.img_stage_sec = {s: [] for s in self.online}

    def count(self, m: dict) -> None:
        """A node's cache hit or computed result."""
        self.hits += 1 if m.get("cached") else 0
        self.misses += 1 if m.get("ran") and m.get("ok") else 0


def _collect(ran: _Ran, ens: tuple[str, ...], keys: dict, evaluate: bool = True) -> EnsembleResult:
    """One ensemble's results: its CSV, config and failures files, metrics and evaluation."""
    interrupts.check()  # safe points: before the ensemble's files, before its evaluation
    cfg = ran.opts.cfg
    label = ensemble_label(ens)
    out = ensemble_dir(ran.opts.out_dir, ran.ds.name, ran.label_cfg, cfg.task, ens)
    tally = _Tally([s.name for s in ran.opts.registry.online()])
    for im in ran.images:
        _tally_image(ran, ens, im, keys[im], tally)
    for m in [ran.metas[ran.ing_keys[s]] for s in ens] + [ran.metas[ran.q_keys[o]] for o in tally.used_q]:
        tally.count(m)
    csv_path = write_ensemble_files(out, ran.ds, ran.label_cfg, ens, tally.estimates, cfg, tally.failed)
    metrics, timing = _ensemble_metrics(ran, ens, tally)
    res = EnsembleResult(ens, label, out, csv_path, len(ran.images), len(tally.estimates), tally.failed,
                         tally.skipped, None, metrics, tally.times, image_keys=dict(keys))
    if evaluate:
        interrupts.check()
        _evaluate_into(res, ran, tally.estimates, timing)
    return res


def _tally_image(ran: _Ran, ens, im, ik, tally: _Tally) -> None:
    """Add one image's node seconds, cache counts, failure or estimates to ``tally``."""
    from bopbench.datasets.types import Estimate

    if isinstance(ik, str):
        tally.failed[im] = ik
        return
    pose_time = 0.0
    for s, ks in ik.online().items():
        sec_s = 0.0
        for k in ks:
            m = ran.metas[k]
            tally.stage_sec[s] += float(m.get("seconds", 0.0))
            pose_time += float(m.get("seconds", 0.0))
            sec_s += float(m.get("seconds", 0.0))
            tally.count(m)
        tally.img_stage_sec.setdefault(s, []).append(sec_s)
    first = ran.opts.registry.per_candidate()[0].name  # where a candidate is skipped
    tally.skipped += sum(1 for k in ik.online()[first] if ran.metas[k].get("skipped"))
    tally.used_q.update(int(o) for o, k in ran.q_keys.items() if k in ik.query)
    m = ran.metas[ik.final]
    if not m["ok"]:
        tally.failed[im] = f"{m.get('failed_stage', 'nms')}: {m.get('reason', '')}"
        return
    if m.get("image_failed"):
        tally.failed[im] = m["image_failed"]
        return
    st = ran.seg_times[(ens, im)]
    t_img = pose_time + (st if st >= 0 else 0.0)
    tally.times[im] = t_img
    v = ran.cache.arrays(ik.final)
    for j in range(len(v["obj_id"])):
        tally.estimates.append(Estimate(scene_id=im[0], im_id=im[1], obj_id=int(v["obj_id"][j]),
                                        score=float(v["score"][j]), R=v["R"][j], t=v["t"][j], time=t_img))


def _ensemble_metrics(ran: _Ran, ens, tally: _Tally) -> tuple[dict[str, float], dict]:
    """``(metrics, timing)``: the tracked metrics of one ensemble (seconds per stage with their
    spread, cache counts, failures) and the per-image time spread per stage."""
    reg, metas, wall = ran.opts.registry, ran.metas, ran.wall
    n = max(len(ran.images), 1)
    ing_sec = 0.0
    for s in ens:
        m = metas[ran.ing_keys[s]]
        ing_sec += float(m.get("seconds", 0.0)) / max(int(m.get("n_images", 1)), 1)
    metrics: dict[str, float] = {reg.spec(s).info.metric: tally.stage_sec[s] / n for s in tally.online}
    metrics[reg.spec("ingestion").info.metric] = ing_sec
    qs = [float(metas[ran.q_keys[o]].get("seconds", 0.0)) for o in tally.used_q]
    metrics[reg.spec("query_caching").info.metric] = float(np.mean(qs)) if qs else 0.0
    times = tally.times
    mean_time = float(np.mean(list(times.values()))) if times else -1.0
    metrics.update({"mean_time": mean_time, "fps": 1.0 / mean_time if mean_time > 0 else 0.0,
                    "cache_hits": float(tally.hits), "cache_misses": float(tally.misses),
                    "failed_images": float(len(tally.failed)), "n_images": float(len(ran.images)),
                    "skipped_candidates": float(tally.skipped), "n_estimates": float(len(tally.estimates)),
                    "wall_seconds_online": wall.get("online", 0.0),
                    "wall_seconds_query_caching": wall.get("query_caching", 0.0)})
    # speed with its spread: per-image seconds of each online stage and of the whole image
    timing = {s: time_spread(v) for s, v in tally.img_stage_sec.items()}
    timing["total"] = time_spread(times.values())
    for s, sp in timing.items():
        name = "time" if s == "total" else reg.spec(s).info.metric
        metrics.update({f"{name}_{k}": sp[k] for k in SPREAD_STATS})
    return metrics, timing


def _evaluate_into(res: EnsembleResult, ran: _Ran, estimates: list, timing: dict) -> None:
    """Evaluate one ensemble's estimates into ``res`` (evaluation.json, matches, score metrics);
    a failure is recorded in ``res.errors`` (the CSV is on disk: report, do not lose it)."""
    from bopbench.evaluation.bootstrap import BootstrapSettings

    o = ran.opts
    try:
        ev = score_estimates(ran.ds, estimates, metrics=tuple(o.metrics), task=o.cfg.task,
                             images=ran.images if len(ran.images) < ran.n_all else None,
                             bootstrap=BootstrapSettings(o.bootstrap, o.bootstrap_seed, o.ci_level) if o.bootstrap else None)
        res.evaluation = write_evaluation(res.out_dir, ev, timing, res.metrics)
        res.metrics.update(score_metrics(res.evaluation))
    except Exception as exc:
        res.errors.append(f"evaluation failed: {type(exc).__name__}: {exc}")
