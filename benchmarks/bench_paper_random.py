"""``freezev2-paper`` end to end with random-weight backends of the released sizes (prints, never asserts).

No weights are downloaded: DINOv2 ViT-g/14 (40 blocks, 1536 wide, SwiGLU; the first ``backends.dinov2_layer``
= 30 kept, as with the released checkpoint) and GeDi (its PointNet++ at 32 dimensions) are built with random
weights (``stages.backends.dinov2.hf_model``, ``stages.backends.gedi.GeDiNet``), so the poses mean nothing but
every stage runs the paper's configuration at the released sizes and its seconds are the real ones. On the tiny
synthetic preset (generated into ``$BOPBENCH_SYNTH_TINY``, default /tmp/bopbench-synth-tiny, if absent), with
the ``tight`` segmenter; threads pinned as the pipeline's nodes pin them. Prints the seconds per object of query
caching and the seconds per image per online stage.

First, the cost of one call of each network: ViT-g on one 224 px crop (a target's visual features, one query
view) and GeDi on 256 points at the two radii of a 120 mm object on 3000 support points (a target's geometric
features), twice each.

Options (environment): ``BENCH_PAPER_IMAGES`` (images, default 1; 0: the per-call costs only), ``BENCH_PAPER_SET`` (``key=value`` overrides
as ``bopbench run --set``, separated by spaces; e.g. ``query.icosphere_subdivisions=0 query.min_views=2``: 12
query views instead of 162, when a CPU cannot afford 162 ViT-g passes per object), ``BENCH_PAPER_SEGMENTER``.
"""
from __future__ import annotations

import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import numpy as np


def random_backends(cfg):
    """The paper's backends with random weights of the released sizes: (visual, geometric)."""
    import torch

    from bopbench.stages.backends.dinov2 import ARCHS, DinoV2Backend, hf_model
    from bopbench.stages.backends.gedi import GeDiBackend, GeDiNet

    torch.manual_seed(0)
    vis = DinoV2Backend(hf_model(ARCHS[cfg.backends.dinov2_arch]), cfg.backends.dinov2_layer, cfg.backends.device)
    geo = GeDiBackend(GeDiNet(dim=cfg.query.geo_dim), device=cfg.backends.device)
    return vis, geo


def main() -> None:
    import torch

    from bopbench.datasets import synth
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.detections import read_detections
    from bopbench.pipelines.config import build_config
    from bopbench.pipelines.threads import pin_threads
    from bopbench.stages.segmentation_ingestion import candidate_masks

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_stages import _queries, _run

    root = Path(os.environ.get("BOPBENCH_SYNTH_TINY", "/tmp/bopbench-synth-tiny"))
    if not (root / "synth" / "test_targets_bop19.json").is_file():
        synth.generate(root, seed=0, preset="tiny")
    ds = BopDataset.open(root, "synth")
    overrides = os.environ.get("BENCH_PAPER_SET", "").split() or None
    cfg = build_config("freezev2-paper", overrides)
    seg = os.environ.get("BENCH_PAPER_SEGMENTER", "tight")
    pin_threads()
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f}; torch threads "
          f"{torch.get_num_threads()}; config freezev2-paper" + (f", overrides {' '.join(overrides)}" if overrides
                                                                 else ""))
    t0 = time.perf_counter()
    vis, geo = random_backends(cfg)
    n_par = sum(p.numel() for p in vis.model.parameters())
    print(f"random DINOv2 {cfg.backends.dinov2_arch} (first {cfg.backends.dinov2_layer} blocks: {n_par / 1e6:.0f} M "
          f"parameters) and GeDi ({sum(p.numel() for p in geo.net.parameters()) / 1e6:.2f} M) built in "
          f"{time.perf_counter() - t0:.1f} s")
    per_call(vis, geo)
    if int(os.environ.get("BENCH_PAPER_IMAGES", 1)) <= 0:
        return
    cands = candidate_masks({seg: read_detections(ds.default_detections(seg))}, ds.targets_bop19(), cfg.ingestion,
                            cfg.task)
    imgs = sorted(cands)[: int(os.environ.get("BENCH_PAPER_IMAGES", 1))]
    used = sorted({c.obj_id for k in imgs for c in cands[k].candidates})
    ds_used = _Objects(ds, used)
    queries, q_secs = _queries(ds_used, cfg, vis, geo, root / "bench-paper-random-cache")
    for o in used:
        q = queries[o]
        print(f"query caching obj {o}: {q_secs[o]:.1f} s (render {q.seconds_render:.1f}, visual {q.seconds_visual:.1f}, "
              f"geometric {q.seconds_geometric:.1f}; {q.n_views} views, |P_Q| = {len(q.points)})")
    n_cand = sum(len(cands[k].candidates) for k in imgs)
    secs, ests, hits, *_ = _run(ds_used, imgs, cands, queries, cfg, vis, geo, None)
    secs.pop("cpu")
    print(f"\n{len(imgs)} image(s), {n_cand / len(imgs):.1f} candidates per image, seconds per image per stage:")
    for k, v in secs.items():
        print(f"  {k:16s} {v / len(imgs):8.3f}")
    print(f"  {'pose time':16s} {sum(secs.values()) / len(imgs):8.3f}   ({len(ests)} poses: random weights, no accuracy)")
    print(f"peak memory (max RSS): {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0:.0f} MiB")


def per_call(vis, geo) -> None:
    """Seconds of one ViT-g pass over a 224 px crop and of GeDi on 256 points x 2 radii, twice each."""
    rng = np.random.default_rng(0)
    crop = rng.integers(0, 255, (1, 224, 224, 3), dtype=np.uint8)
    support = rng.normal(size=(3000, 3)) * 40.0
    for _ in range(2):
        t0 = time.perf_counter()
        vis.dense_features(crop)
        t1 = time.perf_counter()
        geo.describe_scales(support, None, support[:256], np.array([36.0, 48.0], np.float32))
        print(f"one call: visual {t1 - t0:.2f} s (one 224 px crop), geometric {time.perf_counter() - t1:.2f} s "
              f"(256 points x 2 radii, 3000 support points)", flush=True)


class _Objects:
    """The dataset restricted to the objects ``used`` (query caching for those only)."""

    def __init__(self, ds, used):
        self._ds, self.obj_ids = ds, list(used)

    def __getattr__(self, name):
        return getattr(self._ds, name)


if __name__ == "__main__":
    main()
