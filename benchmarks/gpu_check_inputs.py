"""Write ``benchmarks/gpu_check_inputs.npz``: the inputs of ``benchmarks/gpu_check.py``, made here
with the whole environment (renderer, Open3D) so that the GPU machine needs neither.

From the tiny synthetic preset (seed 0), oracle masks, the reduced settings of the tests (800
query points, 42 views, 800 dense target points), XFeat + FPFH:
- the query features of the object with the most candidates (``query.*``: QueryFeatures.to_arrays);
- the target features of its first two candidates (``target0.*``, ``target1.*``);
- two 224 x 224 RGB crops around those candidates (``crops``, uint8) for XFeat and DINOv2;
- the first candidate's dense depth cloud in mm (``cloud``) and its sparse points (``cloud_at``)
  for GeDi.

Usage: python benchmarks/gpu_check_inputs.py [SYNTH_ROOT]   (default: a temporary folder; the
tiny preset is generated there when absent). The file is small (well under 1 MiB).
"""
from __future__ import annotations

import os
import sys
import tempfile
from collections import Counter
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

import numpy as np

OUT = Path(__file__).resolve().parent / "gpu_check_inputs.npz"
SETTINGS = ["query.n_points=800", "query.icosphere_subdivisions=1", "query.min_views=4", "target.n_dense_points=800"]
CROP = 224


def _crop(rgb: np.ndarray, bbox) -> np.ndarray:
    """A CROP x CROP window centred on the box (clamped to the image)."""
    x, y, w, h = (int(v) for v in bbox)
    cx = min(max(x + w // 2, CROP // 2), rgb.shape[1] - CROP // 2)
    cy = min(max(y + h // 2, CROP // 2), rgb.shape[0] - CROP // 2)
    return np.ascontiguousarray(rgb[cy - CROP // 2:cy + CROP // 2, cx - CROP // 2:cx + CROP // 2])


def main() -> None:
    from bopbench.core.camera import depth_to_points
    from bopbench.core.renderer import Renderer
    from bopbench.core.rle import rle_to_mask
    from bopbench.datasets import synth
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.detections import read_detections
    from bopbench.pipelines.config import build_config
    from bopbench.stages.backends import get_geometric, get_visual
    from bopbench.stages.query_caching import query_features
    from bopbench.stages.segmentation_ingestion import candidate_masks
    from bopbench.stages.target_features import target_features

    root = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="gpu-check-inputs-"))
    if not (root / "synth" / "test_targets_bop19.json").is_file():
        synth.generate(root, seed=0, preset="tiny")
    ds = BopDataset.open(root, "synth")
    cfg = build_config("freezev2", SETTINGS)
    vis, geo = get_visual("xfeat", cfg.backends), get_geometric("fpfh", cfg.backends)
    cands = candidate_masks({"oracle": read_detections(ds.default_detections("oracle"))}, ds.targets_bop19(),
                            cfg.ingestion, cfg.task)
    flat = [(im, c) for im in sorted(cands) for c in cands[im].candidates]
    obj = Counter(int(c.obj_id) for _, c in flat).most_common(1)[0][0]
    chosen = [(im, c) for im, c in flat if int(c.obj_id) == obj][:2]
    q = query_features(ds.model(obj), ds.objects[obj], cfg.query, vis, geo,
                       Renderer(cfg.query.image_size, cfg.query.image_size))
    out = {f"query.{k}": v for k, v in q.to_arrays().items()}
    crops = []
    for n, (im, c) in enumerate(chosen):
        rgb, depth, K = ds.rgb(*im), ds.depth_mm(*im), ds.camera(*im).K
        tf = target_features(rgb, depth, K, c, q, replace(cfg.target), vis, geo)
        out.update({f"target{n}.{k}": v for k, v in tf.to_arrays().items()})
        crops.append(_crop(rgb, c.bbox))
        if n == 0:
            mask = rle_to_mask(c.mask_rle) & (depth > 0)
            cloud, _ = depth_to_points(depth, K, mask=mask)
            keep = np.random.default_rng(0).permutation(len(cloud))[:cfg.target.n_dense_points]
            out["cloud"] = cloud[np.sort(keep)].astype(np.float32)
            out["cloud_at"] = np.asarray(tf.points, np.float32)
    out["crops"] = np.stack(crops)
    out["obj_id"] = np.array(obj)
    np.savez_compressed(OUT, **out)
    print(f"{OUT}: {OUT.stat().st_size / 1024:.0f} KiB; object {obj}, {len(q.points)} query points, "
          f"{len(chosen)} candidates, cloud of {len(out['cloud'])} points")


if __name__ == "__main__":
    main()
