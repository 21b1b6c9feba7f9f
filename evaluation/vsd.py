"""VSD (Visible Surface Discrepancy, unitless, in [0, 1]) from distance images.

The rendering-free half of VSD: z-depth to distance images, the visibility masks, the step
cost over the misalignment tolerances, the boxes a pair is scored on, and the sphere test the
BOP toolkit uses to skip pairs that cannot overlap. Rendering the model at a pose (and the
single-pair :func:`bopbench.evaluation.vsd_render.vsd`) lives in
:mod:`bopbench.evaluation.vsd_render`, which builds on this module.

Conventions as in :mod:`bopbench.evaluation.pose_error`: mm, ``x_cam = R @ x_model + t``,
``K`` (3, 3) in px. Definitions: Hodan et al., ECCV'18, and the BOP Challenge 2019 rules, in
the BOP toolkit's order of operations (float32 visibility tests, float64 distances).
"""
from __future__ import annotations

import numpy as np

from bopbench.core.visibility import depth_to_dist, visib_mask  # noqa: F401  (the VSD's own steps)


def vsd_from_dist(dist_est: np.ndarray, dist_gt: np.ndarray, dist_test: np.ndarray, delta: float,
                  taus: np.ndarray, diameter: float | None = None,
                  visib_mode: str = "bop19") -> np.ndarray:
    """VSD with the step cost, from three aligned distance images (same crop, mm).

    Pixels outside the crop must have both rendered distances 0 (they then contribute nothing).

    Args:
        dist_est, dist_gt: (h, w) float64 distances of the model rendered at the estimated /
            ground-truth pose (0 = background).
        dist_test: (h, w) float64 distances of the test depth image.
        delta: visibility tolerance, mm.
        taus: (T,) misalignment tolerances (fractions of ``diameter`` if given, else mm).
        diameter: object diameter in mm to normalise the distances by (BOP19), or None.
    Returns:
        (T,) float64 errors in [0, 1]; all 1.0 when neither pose is visible.
    """
    taus = np.asarray(taus, dtype=np.float64).reshape(-1)
    visib_gt = visib_mask(dist_test, dist_gt, delta, visib_mode)
    visib_est = visib_mask(dist_test, dist_est, delta, visib_mode)
    visib_est |= visib_gt & (dist_est > 0)
    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    if union_count == 0:
        return np.ones(len(taus))
    comp_count = union_count - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if diameter is not None:
        dists /= diameter
    costs = (dists[None, :] >= taus[:, None]).sum(axis=1)
    return (costs + comp_count) / float(union_count)


def nonzero_box(depth: np.ndarray) -> tuple[int, int, int, int] | None:
    """Tight box ``(y0, y1, x0, x1)`` (half-open) of the non-zero pixels of an (H, W) image, or None."""
    rows = np.flatnonzero(depth.any(axis=1))
    if rows.size == 0:
        return None
    cols = np.flatnonzero(depth.any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


def union_box(a, b):
    """Union of two boxes from :func:`nonzero_box` (either may be None)."""
    if a is None:
        return b
    if b is None:
        return a
    return min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])


def sphere_projections_overlap(radius: float, t_a: np.ndarray, t_b: np.ndarray) -> bool:
    """Whether the image projections of two spheres of ``radius`` mm centred at ``t_a``,
    ``t_b`` (camera frame, mm) overlap (the approximation the BOP toolkit uses to skip VSD)."""
    t_a = np.asarray(t_a, dtype=np.float64).reshape(3)
    t_b = np.asarray(t_b, dtype=np.float64).reshape(3)
    if t_a[2] == 0 or t_b[2] == 0:
        return False
    d = np.linalg.norm((t_a / t_a[2])[:2] - (t_b / t_b[2])[:2])
    return bool(d < radius * (1.0 / t_a[2] + 1.0 / t_b[2]))
