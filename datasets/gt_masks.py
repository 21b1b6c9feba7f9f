"""GT masks of a dataset that ships none: computed from the GT poses, the models and the depth images.

As the official toolkit's ``scripts/calc_gt_masks.py``: each GT instance's model (the models the
method renders: ``models/``, T-LESS ``models_cad/``) is rendered alone at its GT pose; its full mask
is where it has depth, its visible mask where, in addition, its distance from the camera is at most
δ behind the measured one or the measurement is missing (the ``bop19`` visibility test), δ being the
dataset's VSD tolerance (15 mm, ITODD 5 mm). One sample per pixel, at its centre.
"""
from __future__ import annotations

import threading

import numpy as np

from bopbench.core.visibility import depth_to_dist, visib_mask


class RenderedMasks:
    """``masks(scene_id, im_id) -> [(full, visible)]``, (H, W) bool each, per GT instance in
    ``scene_gt.json`` order. One renderer per image size, made on first use (in the calling thread)."""

    def __init__(self, ds):
        self.ds = ds
        self._renderers: dict[tuple[int, int, int], object] = {}
        self._lock = threading.Lock()

    def _renderer(self, width: int, height: int):
        from bopbench.core.renderer import Renderer

        key = (width, height, threading.get_ident())
        with self._lock:
            r = self._renderers.get(key)
            if r is None:
                r = self._renderers[key] = Renderer(width, height, msaa=False)
        return r

    def __call__(self, scene_id: int, im_id: int) -> list[tuple[np.ndarray, np.ndarray]]:
        ds = self.ds
        gts = ds.gt(scene_id, im_id)
        if not gts:
            return []
        K = ds.camera(scene_id, im_id).K
        depth = ds.depth_mm(scene_id, im_id)
        dist_test = depth_to_dist(depth, K)
        ren = self._renderer(depth.shape[1], depth.shape[0])
        delta = ds.layout.vsd_delta_mm
        out = []
        for g in gts:
            key = (ds.name, "gt-mask", int(g.obj_id))
            if not ren.has_mesh(key):
                ren.add_mesh(key, ds.model(g.obj_id))
            dist = depth_to_dist(ren.render_depth(key, g.R, g.t, K), K)
            out.append((dist > 0, visib_mask(dist_test, dist, delta, "bop19")))
        return out


def rendered_masks(ds) -> RenderedMasks:
    """The GT masks of ``ds`` computed from its GT poses (see the module docstring)."""
    return RenderedMasks(ds)
