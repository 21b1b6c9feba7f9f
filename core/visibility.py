"""Distance images and the BOP visibility test of a rendered model against a measured depth image.

Used by the VSD (:mod:`bopbench.evaluation.vsd`) and by the visible GT masks computed from GT
poses (:mod:`bopbench.datasets.gt_masks`, the toolkit's ``calc_gt_masks.py``). Units: mm; ``K``
(3, 3) in px; float32 visibility tests and float64 distances, in the BOP toolkit's order.
"""
from __future__ import annotations

import numpy as np


def depth_to_dist(depth_mm: np.ndarray, K: np.ndarray, x0: int = 0, y0: int = 0) -> np.ndarray:
    """Distance image (float64 mm from the camera centre) of a z-depth image.

    ``dist[v, u] = sqrt((X)^2 + (Y)^2 + Z^2)`` with ``X = (u - cx) / fx * Z`` and
    ``Y = (v - cy) / fy * Z``; 0 where the depth is 0.

    Args:
        depth_mm: (h, w) depth (float32 or float64, mm, 0 = missing), possibly a crop whose
            top-left pixel is ``(x0, y0)`` of the full image.
        K: (3, 3) intrinsics of the full image.
    Returns:
        (h, w) float64 distances, mm.
    """
    h, w = depth_mm.shape
    px = (np.arange(x0, x0 + w, dtype=np.int64) - K[0, 2]) / np.float64(K[0, 0])
    py = (np.arange(y0, y0 + h, dtype=np.int64) - K[1, 2]) / np.float64(K[1, 1])
    return np.sqrt(np.multiply(px[None, :], depth_mm) ** 2 + np.multiply(py[:, None], depth_mm) ** 2
                   + depth_mm.astype(np.float64) ** 2)


def visib_mask(dist_test: np.ndarray, dist_model: np.ndarray, delta: float,
               visib_mode: str = "bop19") -> np.ndarray:
    """Visible part of a rendered model given the test distance image (both (h, w) mm).

    ``"bop19"``: visible where the model is rendered (``dist_model > 0``) and either in front
    of the measured surface within ``delta`` (``dist_model - dist_test <= delta``, compared in
    float32) or where the measurement is missing (``dist_test == 0``). ``"bop18"``: missing
    measurements count as not visible.
    """
    diff = dist_model.astype(np.float32) - dist_test.astype(np.float32)
    if visib_mode == "bop19":
        return ((diff <= delta) | (dist_test == 0)) & (dist_model > 0)
    if visib_mode == "bop18":
        return (diff <= delta) & (dist_test > 0) & (dist_model > 0)
    raise ValueError(f"unknown visib_mode {visib_mode!r}; known: 'bop19', 'bop18'")
