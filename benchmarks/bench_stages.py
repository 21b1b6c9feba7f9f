"""Benchmark of the FreeZeV2 stages (``make perf``; prints, never asserts).

On the default synthetic preset (generated once into ``$BOPBENCH_SYNTH_DEFAULT`` or
/tmp/bopbench-synth-default), with the oracle segmenter and the default configuration (paper
settings: 10 000 RANSAC iterations, M = N + 1, XFeat + FPFH):

- seconds per image per stage (target features, matching, refinement, NMS; "pose time" = their
  sum) and query caching seconds per object;
- sparse (FreeZeV2) vs dense (FreeZe-style) target features on the same images: seconds per
  image and accuracy side by side, with the time ratio;
- RANSAC hypotheses scored per second (matching's scoring loop);
- peak memory (max RSS) of this process.

Accuracy: the fraction of GT instances with visib_fract >= 0.5 that get a pose with
MSSD < 0.1 x diameter, and AR_MSSD / AR_MSPD of ``bopbench.evaluation`` when it runs.

Threads are pinned exactly as the pipeline's nodes pin them (``pipelines.threads.pin_threads``: one torch,
BLAS/OpenMP and Open3D thread), so the seconds printed are what a ``bopbench run`` user gets per node.
The presets in ``BENCH_STAGES_PRESETS`` (default ``freezev2,freezev2-accurate``) run side by side on the
same images, each with the ingestion of its own config (M = N + 1 vs 2N).

Options (environment): ``BENCH_STAGES_IMAGES`` (images for the per-stage timing, default all 50),
``BENCH_STAGES_DENSE_IMAGES`` (images of the sparse-vs-dense comparison, default 8),
``BENCH_STAGES_SEGMENTER`` (default ``oracle``), ``BENCH_STAGES_SEED`` (the run seed, from which every candidate's
RANSAC seed is derived as in the DAG; default the preset's ``seed``: rerun with other seeds to measure the seed
noise), ``BENCH_STAGES_SET`` (``key=value`` overrides as ``bopbench run --set``, separated by spaces, applied to
every preset, e.g. ``refinement.icp_relative_change=1e-6 refinement.icp_source_stride=1``: Open3D's default tolerance, every source point).
``BENCH_STAGES_DENSE_IMAGES=0`` skips the sparse-vs-dense comparison. Query features are cached as .npz beside
the dataset (keyed by the query config), so a rerun measures the online stages only.
"""
from __future__ import annotations

import hashlib
import json
import os
import resource
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import numpy as np


def _dataset(root: Path):
    from bopbench.datasets import synth
    from bopbench.datasets.bop import BopDataset

    if not (root / "synth" / "test_targets_bop19.json").is_file():
        t0 = time.perf_counter()
        synth.generate(root, seed=0, preset="default")
        print(f"generated the default synthetic preset in {root} ({time.perf_counter() - t0:.1f} s)")
    return BopDataset.open(root, "synth")


def _queries(ds, cfg, vis, geo, cache_dir: Path):
    from bopbench.core.renderer import Renderer
    from bopbench.stages.query_caching import QueryFeatures, query_features

    key = hashlib.sha1(json.dumps([asdict(cfg.query), cfg.backends.visual, cfg.backends.geometric],
                                  sort_keys=True, default=str).encode()).hexdigest()[:12]
    cache_dir.mkdir(parents=True, exist_ok=True)
    rend = None
    out, secs = {}, {}
    for o in ds.obj_ids:
        p = cache_dir / f"query_{o}_{key}.npz"
        if p.is_file():
            out[o] = QueryFeatures.load(p)
        else:
            rend = rend or Renderer(cfg.query.image_size, cfg.query.image_size)
            out[o] = query_features(ds.model(o), ds.objects[o], cfg.query, vis, geo, rend)
            out[o].save(p)
        secs[o] = out[o].seconds
    return out, secs


def _run(ds, images, cands, queries, cfg, vis, geo, meshes=None):
    """Pose every image (run seed ``cfg.seed``); return (seconds per stage summed, estimates, per-target hits,
    n_scored, t_scoring)."""
    from bopbench.datasets.types import Estimate
    from bopbench.evaluation.pose_error import mssd
    from bopbench.evaluation.symmetries import symmetry_transforms
    from bopbench.stages.pose_estimation import image_poses

    secs = {"target_features": 0.0, "matching": 0.0, "refinement": 0.0, "nms": 0.0}
    cpu0 = time.process_time()
    ests, hits = [], []
    n_scored, t_scoring = 0, 0.0
    syms = {o: symmetry_transforms(ds.objects[o]) for o in ds.obj_ids}
    pts = {o: ds.model_eval(o).vertices for o in ds.obj_ids}
    for key in images:
        ic = cands[key]
        rgb, depth, K = ds.rgb(*key), ds.depth_mm(*key), ds.camera(*key).K
        final, s, chains = image_poses(rgb, depth, K, ic, queries, cfg, vis, geo, seed=cfg.seed, objects=ds.objects,
                                       meshes=meshes)
        for k, v in s.items():
            secs[k] += v
        for ch in chains:
            if ch.coarse is not None:
                n_scored += ch.coarse.n_valid_hypotheses
                t_scoring += ch.coarse.seconds_scoring
        t_img = sum(s.values())
        ests += [Estimate(key[0], key[1], p.obj_id, float(p.s_final), p.R, p.t, t_img) for p in final]
        for gt, info in zip(ds.gt(*key), ds.gt_info(*key)):
            if info.visib_fract < 0.5:
                continue
            d = ds.objects[gt.obj_id].diameter
            e = min((mssd(p.R, p.t, gt.R, gt.t, pts[gt.obj_id], syms[gt.obj_id]) for p in final
                     if p.obj_id == gt.obj_id), default=np.inf)
            hits.append(e < 0.1 * d)
    secs["cpu"] = time.process_time() - cpu0  # process CPU seconds (all threads), incl. the MSSD check
    return secs, ests, hits, n_scored, t_scoring


def _ar(ds, ests, images) -> str:
    try:
        from bopbench.evaluation.bop19 import evaluate_bop19

        r = evaluate_bop19(ds, ests, metrics=("mssd", "mspd"), progress=False, images=list(images))
        return f"AR_MSSD {r['AR_MSSD']:.3f}  AR_MSPD {r['AR_MSPD']:.3f}"
    except Exception as exc:  # the evaluation package is developed concurrently
        return f"AR unavailable ({type(exc).__name__}: {exc})"


def _presets_side_by_side(ds, imgs, seg, presets, first, first_seed, overrides, queries, vis, geo,
                          meshes) -> None:
    """Seconds per image per stage and accuracy of each preset on the same images (the first preset's run is
    ``first``, all at run seed ``first_seed``, with the ``--set`` ``overrides``); presets whose query config
    differs from the first's are skipped (their query is not cached)."""
    from bopbench.datasets.detections import read_detections
    from bopbench.pipelines.config import build_config
    from bopbench.stages.segmentation_ingestion import candidate_masks

    base = build_config(presets[0], overrides)
    rows = {presets[0]: first}
    for name in presets[1:]:
        cfg = replace(build_config(name, overrides), seed=first_seed)
        if cfg.query != base.query or cfg.backends != base.backends:
            print(f"(preset {name}: other query/backends than {presets[0]}; skipped)")
            continue
        cands = candidate_masks({seg: read_detections(ds.default_detections(seg))}, ds.targets_bop19(),
                                cfg.ingestion, cfg.task)
        s, e, hh, _, _ = _run(ds, imgs, cands, queries, cfg, vis, geo, meshes)
        s.pop("cpu")
        rows[name] = (s, e, hh)
    n = len(imgs)
    print(f"\npresets side by side, same {n} images, seconds per image per stage:")
    print(f"  {'stage':16s} " + " ".join(f"{p:>18s}" for p in rows))
    for k in first[0]:
        print(f"  {k:16s} " + " ".join(f"{r[0][k] / n:18.3f}" for r in rows.values()))
    print(f"  {'pose time':16s} " + " ".join(f"{sum(r[0].values()) / n:18.3f}" for r in rows.values()))
    for p, (s, e, hh) in rows.items():
        print(f"  {p}: MSSD < 0.1 d {np.mean(hh):.3f} of {len(hh)} targets; {_ar(ds, e, imgs)}")


def _sparse_vs_dense(ds, sub, imgs, cands, queries, cfg, vis, geo, first, meshes) -> None:
    """Sparse (FreeZeV2) vs dense (FreeZe-style) target features on the images ``sub`` (non-empty), side by side;
    ``first`` = (secs, ests, hits, cpu) of the sparse run on ``imgs``, reused when ``sub == imgs``."""
    nd = len(sub)
    secs, ests, hits, cpu = first
    dense_cfg = replace(cfg, target=replace(cfg.target, mode="dense"))
    if sub == imgs:
        s_sp, e_sp, h_sp = secs, ests, hits
    else:  # measured again on the subset, right beside the dense run
        s_sp, e_sp, h_sp, _, _ = _run(ds, sub, cands, queries, cfg, vis, geo, meshes)
    s_de, e_de, h_de, _, _ = _run(ds, sub, cands, queries, dense_cfg, vis, geo, meshes)
    cpu_sp, cpu_de = s_sp.pop("cpu", cpu), s_de.pop("cpu")
    print(f"\nsparse vs dense target features, same {nd} images (seconds per image):")
    print(f"  {'stage':16s} {'sparse':>8s} {'dense':>8s} {'dense/sparse':>13s}")
    for k in s_sp:
        a, b = s_sp[k] / nd, s_de[k] / nd
        print(f"  {k:16s} {a:8.3f} {b:8.3f} {b / max(a, 1e-9):13.1f}")
    a, b = sum(s_sp.values()) / nd, sum(s_de.values()) / nd
    print(f"  {'pose time':16s} {a:8.3f} {b:8.3f} {b / max(a, 1e-9):13.1f}   (target: sparse >= 5x faster)")
    print(f"  {'process CPU':16s} {cpu_sp / nd:8.3f} {cpu_de / nd:8.3f} {cpu_de / max(cpu_sp, 1e-9):13.1f}")
    print(f"  accuracy (MSSD < 0.1 d): sparse {np.mean(h_sp):.3f}  dense {np.mean(h_de):.3f} ({len(h_sp)} targets)")
    print(f"  sparse: {_ar(ds, e_sp, sub)}\n  dense:  {_ar(ds, e_de, sub)}")


def main() -> None:
    import torch
    from threadpoolctl import threadpool_info

    from bopbench.datasets.detections import read_detections
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.threads import pin_threads
    from bopbench.stages.backends import get_geometric, get_visual
    from bopbench.stages.segmentation_ingestion import candidate_masks

    root = Path(os.environ.get("BOPBENCH_SYNTH_DEFAULT", "/tmp/bopbench-synth-default"))
    seg = os.environ.get("BENCH_STAGES_SEGMENTER", "oracle")
    presets = [p for p in os.environ.get("BENCH_STAGES_PRESETS", "freezev2,freezev2-accurate").split(",") if p]
    ds = _dataset(root)
    overrides = os.environ.get("BENCH_STAGES_SET", "").split() or None
    cfg = build_config(presets[0], overrides)
    seed = os.environ.get("BENCH_STAGES_SEED", "").strip()
    if seed:
        if not seed.lstrip("-").isdigit():
            sys.exit(f"BENCH_STAGES_SEED: expected an integer run seed, got {seed!r}")
        cfg = replace(cfg, seed=int(seed))
    pin_threads()  # exactly as every pipeline node does before it runs a stage
    pools = ", ".join(f"{p['internal_api']} {p['num_threads']}" for p in threadpool_info())
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f} (the CPU may be shared: "
          f"timings are upper bounds); threads pinned as the pipeline's nodes: torch {torch.get_num_threads()}, "
          f"{pools}")
    print(f"config: {cfg.backends.visual} + {cfg.backends.geometric}, RANSAC {cfg.matching.ransac_iterations} "
          f"iterations (top-up to {cfg.matching.ransac_min_valid} valid, max x{cfg.matching.ransac_max_factor}), "
          f"k = {cfg.matching.k}, hypotheses refined {cfg.matching.n_hypotheses}, M = N + "
          f"{cfg.ingestion.extra_masks}, segmenter {seg}, run seed {cfg.seed}"
          + (f", overrides {' '.join(overrides)}" if overrides else ""))
    vis = get_visual(cfg.backends.visual, cfg.backends)
    geo = get_geometric(cfg.backends.geometric, cfg.backends)

    t0 = time.perf_counter()
    queries, q_secs = _queries(ds, cfg, vis, geo, root / "bench-stages-cache")
    print(f"query caching: {np.mean(list(q_secs.values())):.1f} s per object (as measured when built; "
          f"{len(queries)} objects, loaded/built in {time.perf_counter() - t0:.1f} s)")

    t0 = time.perf_counter()
    cands = candidate_masks({seg: read_detections(ds.default_detections(seg))}, ds.targets_bop19(), cfg.ingestion,
                            cfg.task)
    t_ing = time.perf_counter() - t0
    images = sorted(cands)
    n_img = int(os.environ.get("BENCH_STAGES_IMAGES", len(images)))
    imgs = images[:n_img]
    n_cand = sum(len(cands[k].candidates) for k in imgs)
    print(f"ingestion: {t_ing / len(images):.4f} s per image; {n_cand / len(imgs):.1f} candidates per image")

    meshes = {o: ds.model(o) for o in ds.obj_ids}
    t0 = time.perf_counter()
    secs, ests, hits, n_scored, t_scoring = _run(ds, imgs, cands, queries, cfg, vis, geo, meshes)
    wall = time.perf_counter() - t0
    cpu = secs.pop("cpu")
    pose = sum(secs.values()) / len(imgs)
    print(f"\nsparse (FreeZeV2), {len(imgs)} images, seconds per image per stage:")
    for k, v in secs.items():
        print(f"  {k:16s} {v / len(imgs):7.3f}")
    print(f"  {'pose time':16s} {pose:7.3f}   (target <= 1.0 s; wall {wall / len(imgs):.3f} s per image; "
          f"process CPU {cpu / len(imgs):.3f} s per image, all threads)")
    print(f"  accuracy: {np.mean(hits):.3f} of {len(hits)} targets (visib >= 0.5) with MSSD < 0.1 d; "
          f"{_ar(ds, ests, imgs)}")
    print(f"RANSAC: {n_scored / max(t_scoring, 1e-9):,.0f} hypotheses scored per second "
          f"({n_scored / max(n_cand, 1):.0f} scored per candidate)")

    if len(presets) > 1:
        _presets_side_by_side(ds, imgs, seg, presets, (secs, ests, hits), cfg.seed, overrides, queries, vis, geo,
                              meshes)

    nd = min(int(os.environ.get("BENCH_STAGES_DENSE_IMAGES", 8)), len(images))
    if nd > 0:
        _sparse_vs_dense(ds, images[:nd], imgs, cands, queries, cfg, vis, geo, (secs, ests, hits, cpu), meshes)
    else:
        print("\nsparse vs dense target features: skipped (BENCH_STAGES_DENSE_IMAGES=0)")

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    print(f"\npeak memory (max RSS): {peak:.0f} MiB (target < 4096 MiB)")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
