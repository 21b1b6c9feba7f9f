"""Point-cloud helpers shared by the feature stages: normals, voxel support clouds, subsampling.

All points are (N, 3) float in mm; outputs are float32 unless stated.
"""
from __future__ import annotations

import numpy as np


def _o3d_cloud(points: np.ndarray, normals: np.ndarray | None = None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if normals is not None:
        pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, dtype=np.float64))
    return pc


def estimate_normals(
    points: np.ndarray,
    radius_mm: float,
    *,
    towards: np.ndarray | None = None,
    reference_normals: np.ndarray | None = None,
    reference_points: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 3) float32 unit normals by PCA of the neighbours within ``radius_mm`` (at most 64).

    Orientation: towards the point ``towards`` (e.g. the camera centre (0, 0, 0) for a depth
    cloud), or, given ``reference_normals`` at ``reference_points`` (e.g. a model's outward
    surface normals), agreeing with the nearest reference normal. Without either, the sign
    is Open3D's arbitrary one.
    """
    import open3d as o3d

    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros((0, 3), np.float32)
    pc = _o3d_cloud(pts)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius_mm), max_nn=64))
    n = np.asarray(pc.normals).copy()
    if towards is not None:
        flip = np.einsum("ij,ij->i", n, np.asarray(towards, dtype=np.float64)[None] - pts) < 0
        n[flip] *= -1
    elif reference_normals is not None:
        from scipy.spatial import cKDTree

        ref_pts = pts if reference_points is None else np.asarray(reference_points, dtype=np.float64)
        _, j = cKDTree(ref_pts).query(pts)
        flip = np.einsum("ij,ij->i", n, np.asarray(reference_normals, dtype=np.float64)[j]) < 0
        n[flip] *= -1
    return n.astype(np.float32)


def voxel_support(points: np.ndarray, voxel_mm: float) -> np.ndarray:
    """One point per occupied voxel of size ``voxel_mm`` (the one nearest the voxel's centroid).

    Deterministic and independent of the input order's quirks beyond ties; returns the (S,)
    sorted int64 indices into ``points`` of the kept points (so they stay exact samples).
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) == 0:
        return np.zeros(0, np.int64)
    keys = np.floor(pts / float(voxel_mm)).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:  # one int64 key per voxel (fast 1-D unique)
        _, inv = np.unique((keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2], return_inverse=True)
    else:
        _, inv = np.unique(keys, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    n_vox = int(inv.max()) + 1
    cnt = np.bincount(inv, minlength=n_vox).astype(np.float64)
    centroid = np.stack([np.bincount(inv, pts[:, k], n_vox) for k in range(3)], axis=1) / cnt[:, None]
    d2 = ((pts - centroid[inv]) ** 2).sum(1)
    order = np.lexsort((np.arange(len(pts)), d2, inv))  # by voxel, then distance, then index
    first = np.ones(len(order), bool)
    first[1:] = inv[order[1:]] != inv[order[:-1]]
    return np.sort(order[first])


def subsample_indices(n: int, k: int, seed: int = 0) -> np.ndarray:
    """Sorted int64 indices of ``min(n, k)`` of ``range(n)``, chosen uniformly with a fixed seed."""
    if n <= k:
        return np.arange(n, dtype=np.int64)
    return np.sort(np.random.default_rng(seed).choice(n, size=k, replace=False)).astype(np.int64)
