"""Why poses fail: a breakdown per object and per cause on a BOP dataset with ground truth (prints, never asserts).

    python benchmarks/failures.py --bop-root ../shared/data/lmo-semireal --dataset lmo --segmentation sam \
        --cache /tmp/cache [--config freezev2] [--set refinement.sar=true ...] [--limit-images N] [--json out.json]

Query features come from the pipeline cache (run ``bopbench run`` with the same ``--cache`` and query config
first); the per-candidate chain (``stages.pose_estimation``) runs again here with its diagnostics. Ground-truth
visible masks are rendered from the GT poses of the annotated objects (``oracle_masks.GTMasks``; unannotated
clutter is not rendered, so its occlusion is missed). For every target (one GT instance) the first cause that applies:

- ``ok``: the final pose has MSSD < 0.1 x diameter;
- ``no good mask``: no candidate mask of the object has IoU >= 0.5 with its visible GT mask (the segmenter
  gave masks on another object or the background, or only a fragment);
- ``mask score``: a good mask got a correct pose, but another candidate's pose scored higher (NMS kept it);
- ``refinement``: a good mask had a correct coarse hypothesis (MSSD < 0.2 d) but its refined pose is wrong:
  ``selection`` when the refined hypothesis was another one (the score picked a wrong hypothesis),
  ``ICP`` when it was that one (ICP drifted, e.g. to a neighbour);
- ``coarse``: a good mask, but no coarse hypothesis within 0.2 d: the correspondences failed.

Diagnostics per object: mask IoU of the best candidate, the fraction of P_T^sparse whose top-1 match
(fused / visual half / geometric half of the descriptor) lies within 0.1 d of the true corresponding model
point (modulo the symmetries), and the fraction of P_T^dense farther than 0.05 d from the posed GT model
(depth outliers, e.g. background at the mask border).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from oracle_masks import GTMasks  # noqa: E402  (the one renderer of GT visible masks)

CAUSES = ("ok", "no good mask", "mask score", "refinement: selection", "refinement: ICP", "coarse")


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 0.0


def _top1_precision(tf, q, R_gt, t_gt, syms, diameter: float) -> dict[str, float]:
    """Fraction of target points whose top-1 query match (fused, visual half, geometric half) is within
    0.1 d of the model point the target point truly is (modulo the symmetries)."""
    from scipy.spatial import cKDTree

    p_model = (np.asarray(tf.points, np.float64) - t_gt) @ R_gt  # target points in the model frame (GT)
    f_t, f_q = np.asarray(tf.features), np.asarray(q.features)
    half = f_t.shape[1] // 2
    pq = np.asarray(q.points, np.float64)
    # the symmetric images of the true model points
    cands = np.einsum("sij,nj->sni", syms[:, :3, :3], p_model) + syms[:, None, :3, 3]
    out = {}
    for name, sl in (("fused", slice(None)), ("visual", slice(0, half)), ("geometric", slice(half, None))):
        j = np.argmax(f_t[:, sl] @ f_q[:, sl].T, axis=1)
        d = np.linalg.norm(cands - pq[j][None], axis=2).min(axis=0)
        out[name] = float(np.mean(d < 0.1 * diameter))
    tree = cKDTree(pq @ R_gt.T + t_gt)
    dd, _ = tree.query(np.asarray(tf.dense_points, np.float64))
    out["depth_outliers"] = float(np.mean(dd > 0.05 * diameter))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bop-root", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--segmentation", required=True, help="one segmenter")
    ap.add_argument("--cache", help="the bopbench cache holding the query features")
    ap.add_argument("--query-dir", help="or: a folder of query_<obj_id>_*.npz (benchmarks/bench_stages.py's cache)")
    ap.add_argument("--config", default="freezev2")
    ap.add_argument("--set", nargs="*", default=[])
    ap.add_argument("--limit-images", type=int)
    ap.add_argument("--json", help="write the per-target records here")
    a = ap.parse_args()

    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.detections import read_detections
    from bopbench.evaluation.pose_error import mssd
    from bopbench.evaluation.symmetries import symmetry_transforms
    from bopbench.pipelines.cache import Cache
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.dag import query_key
    from bopbench.pipelines.threads import pin_threads
    from bopbench.stages.nms import final_poses
    from bopbench.stages.pose_estimation import candidate_pose
    from bopbench.stages.query_caching import QueryFeatures
    from bopbench.stages.segmentation_ingestion import candidate_masks
    from bopbench.core.rle import rle_to_mask

    pin_threads()  # as the pipeline's nodes run
    cfg = build_config(a.config, a.set)
    ds = BopDataset.open(Path(a.bop_root), a.dataset)
    queries = {}
    for o in ds.obj_ids:
        if a.query_dir:
            found = sorted(Path(a.query_dir).glob(f"query_{o}_*.npz"))
            if not found:
                sys.exit(f"no query_{o}_*.npz in {a.query_dir}: run benchmarks/bench_stages.py first")
            queries[o] = QueryFeatures.load(found[0])
            continue
        if not a.cache:
            sys.exit("give --cache (a bopbench cache) or --query-dir")
        k = query_key(ds, o, cfg)
        cache = Cache(a.cache)
        if not cache.has(k):
            sys.exit(f"no query features of obj {o} in {a.cache} (key {k}): run `bopbench run` with this "
                     "--cache and query config first")
        queries[o] = QueryFeatures.from_arrays(cache.arrays(k))
    from bopbench.stages.backends import get_geometric, get_visual

    b = cfg.backends
    vis, geo = get_visual(b.visual, cfg=b), get_geometric(b.geometric, cfg=b)
    cands = candidate_masks({a.segmentation: read_detections(ds.default_detections(a.segmentation))},
                            ds.targets_bop19(), cfg.ingestion, cfg.task)
    images = sorted(cands)[: a.limit_images]
    pts = {o: ds.model_eval(o).vertices for o in ds.obj_ids}
    syms = {o: symmetry_transforms(ds.objects[o]) for o in ds.obj_ids}
    syms_coarse = {o: symmetry_transforms(ds.objects[o], 0.05) for o in ds.obj_ids}
    meshes = {o: ds.model(o) for o in ds.obj_ids}
    gt_masks = GTMasks(ds)
    records = []
    t0 = time.perf_counter()
    for key in images:
        rgb, depth, K = ds.rgb(*key), ds.depth_mm(*key), ds.camera(*key).K
        gts = ds.gt(*key)
        lab = gt_masks.label(*key)
        ic = cands[key]
        chains = [candidate_pose(rgb, depth, K, c, queries[c.obj_id], cfg, vis, geo, None, key[0], key[1],
                                 ds.objects[c.obj_id], meshes[c.obj_id]) for c in ic.candidates]
        for gi, g in enumerate(gts):
            o, d = g.obj_id, ds.objects[g.obj_id].diameter
            gmask = lab == gi
            if ic.inst_count(o) is None:
                continue
            mine = [(c, ch) for c, ch in zip(ic.candidates, chains) if c.obj_id == o]
            final = final_poses([ch.refined for _, ch in mine], ic.inst_count(o), float(d), cfg.nms, cfg.task)
            e_final = min((mssd(p.R, p.t, g.R, g.t, pts[o], syms[o]) / d for p in final), default=np.inf)
            cinfo = []
            for c, ch in mine:
                iou = _iou(rle_to_mask(c.mask_rle).astype(bool), gmask)
                e_ref = mssd(ch.refined.R, ch.refined.t, g.R, g.t, pts[o], syms[o]) / d if ch.coarse else np.inf
                e_hyp = []
                if ch.coarse is not None and ch.coarse.valid:
                    hR = ch.coarse.hyp_R if len(ch.coarse.hyp_R) else ch.coarse.R[None]
                    ht = ch.coarse.hyp_t if len(ch.coarse.hyp_t) else ch.coarse.t[None]
                    e_hyp = [mssd(R_, t_, g.R, g.t, pts[o], syms[o]) / d for R_, t_ in zip(hR, ht)]
                diag = _top1_precision(ch.target, queries[o], g.R, g.t, syms_coarse[o], d) if ch.target else {}
                cinfo.append(dict(iou=iou, e_refined=e_ref, e_hyp=e_hyp, hyp_index=int(ch.refined.hyp_index),
                                  s_final=float(ch.refined.s_final), sar=bool(ch.refined.sar_rotated),
                                  mask_px=int(rle_to_mask(c.mask_rle).sum()), reason=ch.reason, **diag))
            good = [ci for ci in cinfo if ci["iou"] >= 0.5]
            if e_final < 0.1:
                cause = "ok"
            elif not good:
                cause = "no good mask"
            elif any(ci["e_refined"] < 0.1 for ci in good):
                cause = "mask score"
            elif any(min(ci["e_hyp"], default=np.inf) < 0.2 for ci in good):
                sel = any(ci["e_hyp"] and ci["e_hyp"][ci["hyp_index"]] < 0.2 for ci in good)
                cause = "refinement: ICP" if sel else "refinement: selection"
            else:
                cause = "coarse"
            records.append(dict(scene_id=key[0], im_id=key[1], obj_id=o, visib_px=int(gmask.sum()),
                                e_final=float(e_final), cause=cause, candidates=cinfo))
    secs = time.perf_counter() - t0

    by_obj = defaultdict(list)
    for r in records:
        by_obj[r["obj_id"]].append(r)
    print(f"{a.dataset} / {a.segmentation} / {cfg.name} {' '.join(a.set)}: {len(records)} targets, "
          f"{len(images)} images, {secs / max(len(images), 1):.1f} s per image (load {os.getloadavg()[0]:.1f})")
    head = f"{'obj':>4s} {'n':>3s} " + " ".join(f"{c[:12]:>12s}" for c in CAUSES)
    head += f" {'IoU':>5s} {'fused':>6s} {'visual':>6s} {'geom':>6s} {'d.out':>6s}"
    print(head)

    def stats(rs):
        best = [max(r["candidates"], key=lambda ci: ci["iou"]) for r in rs if r["candidates"]]
        goodc = [ci for r in rs for ci in r["candidates"] if ci["iou"] >= 0.5 and "fused" in ci]
        m = lambda k: np.mean([ci[k] for ci in goodc]) if goodc else float("nan")  # noqa: E731
        return (np.mean([b["iou"] for b in best]) if best else float("nan"), m("fused"), m("visual"), m("geometric"),
                m("depth_outliers"))

    for o in sorted(by_obj) + ["all"]:
        rs = records if o == "all" else by_obj[o]
        counts = [sum(r["cause"] == c for r in rs) for c in CAUSES]
        iou, fu, vi, ge, do = stats(rs)
        print(f"{o!s:>4s} {len(rs):3d} " + " ".join(f"{n:12d}" for n in counts)
              + f" {iou:5.2f} {fu:6.2f} {vi:6.2f} {ge:6.2f} {do:6.2f}")
    if a.json:
        Path(a.json).write_text(json.dumps(records, indent=1, default=float))


if __name__ == "__main__":
    main()
