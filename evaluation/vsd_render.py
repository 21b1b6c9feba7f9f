"""Depth renders for VSD, made once per pose and reused across every pair they take part in.

The BOP toolkit renders both poses of every (estimate, GT) pair over the whole image and
converts three whole depth images to distance images per pair. Here each pose (a GT instance
or an estimate) is rendered once per image, only its bounding box of rendered pixels is kept
(as a distance image), and each pair is scored on the union of the two boxes only: outside
it both renders are empty, so those pixels count in no mask.
"""
from __future__ import annotations

from collections.abc import Hashable

import numpy as np

from .pose_error import depth_to_dist, nonzero_box, union_box, vsd_from_dist


class PoseDistances:
    """Cache of rendered distance images of one test image, keyed by pose id.

    Args:
        renderer: a :class:`bopbench.core.renderer.Renderer` of the image size, with the
            models added.
        K: (3, 3) intrinsics of the image.
        depth_test_mm: (H, W) float32 test depth, mm (0 = missing).
    """

    def __init__(self, renderer, K: np.ndarray, depth_test_mm: np.ndarray):
        self.renderer = renderer
        self.K = np.asarray(K, dtype=np.float64)
        self.depth_test = depth_test_mm
        self._dist_test: np.ndarray | None = None
        self._cache: dict[Hashable, tuple[tuple[int, int, int, int] | None, np.ndarray | None]] = {}
        self.n_renders = 0

    @property
    def dist_test(self) -> np.ndarray:
        """(H, W) float64 distance image of the test depth (computed once)."""
        if self._dist_test is None:
            self._dist_test = depth_to_dist(self.depth_test, self.K)
        return self._dist_test

    def get(self, pose_id: Hashable, key: Hashable, R: np.ndarray, t: np.ndarray):
        """``(box, dist_crop)`` of the renderer's mesh ``key`` at (R, t mm); box None if empty."""
        hit = self._cache.get(pose_id)
        if hit is None:
            depth = self.renderer.render_depth(key, R, np.asarray(t, dtype=np.float64).reshape(3), self.K)
            self.n_renders += 1
            box = nonzero_box(depth)
            crop = None
            if box is not None:
                y0, y1, x0, x1 = box
                crop = depth_to_dist(depth[y0:y1, x0:x1], self.K, x0, y0)
            hit = self._cache[pose_id] = (box, crop)
        return hit

    def vsd(self, est, gt, delta: float, taus: np.ndarray, diameter: float) -> np.ndarray:
        """VSD errors (T,) of two cached renders ``est``/``gt`` = ``(box, dist_crop)``."""
        (box_e, d_e), (box_g, d_g) = est, gt
        box = union_box(box_e, box_g)
        if box is None:
            return np.ones(len(taus))
        y0, y1, x0, x1 = box
        shape = (y1 - y0, x1 - x0)
        return vsd_from_dist(_paste(d_e, box_e, box, shape), _paste(d_g, box_g, box, shape),
                             self.dist_test[y0:y1, x0:x1], delta, taus, diameter)


def _paste(crop, crop_box, box, shape) -> np.ndarray:
    """Place ``crop`` (covering ``crop_box``) into a zero image covering ``box``."""
    if crop_box == box:
        return crop
    out = np.zeros(shape)
    if crop is not None:
        y0, x0 = crop_box[0] - box[0], crop_box[2] - box[2]
        out[y0:y0 + crop.shape[0], x0:x0 + crop.shape[1]] = crop
    return out
