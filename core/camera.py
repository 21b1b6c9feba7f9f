"""Pinhole camera: projection and back-projection with intrinsics ``K`` (3, 3), in mm and px.

Pixel convention (BOP / OpenCV): ``u`` = column, ``v`` = row; the centre of pixel (u, v) is at
integer coordinates, i.e. ``u = fx * x / z + cx``.
"""
from __future__ import annotations

import numpy as np


def K_from_fxfy(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Build the (3, 3) float64 intrinsics matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def project(pts_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project (N, 3) camera-frame points (mm, z > 0) to (N, 2) pixel coordinates (u, v)."""
    pts = np.asarray(pts_cam, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = pts[:, 2]
    uv = np.empty((len(pts), 2))
    uv[:, 0] = K[0, 0] * pts[:, 0] / z + K[0, 1] * pts[:, 1] / z + K[0, 2]
    uv[:, 1] = K[1, 1] * pts[:, 1] / z + K[1, 2]
    return uv


def backproject(uv: np.ndarray, depth_mm: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Lift (N, 2) pixels (u, v) with (N,) z-depths in mm to (N, 3) camera-frame points in mm."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(depth_mm, dtype=np.float64).reshape(-1)
    K = np.asarray(K, dtype=np.float64)
    y = (uv[:, 1] - K[1, 2]) * z / K[1, 1]
    x = ((uv[:, 0] - K[0, 2]) * z - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y, z], axis=1)


def depth_to_points(
    depth_mm: np.ndarray, K: np.ndarray, mask: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every valid pixel of a depth map.

    Args:
        depth_mm: (H, W) z-depth in mm; 0 (or non-finite) means missing.
        K: (3, 3) intrinsics.
        mask: optional (H, W) bool, restricts the pixels.
    Returns:
        pts (N, 3) float64 camera-frame mm, and uv (N, 2) int64 pixel coordinates (u, v), in
        row-major pixel order.
    """
    depth = np.asarray(depth_mm)
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    v, u = np.nonzero(valid)
    uv = np.stack([u, v], axis=1).astype(np.int64)
    return backproject(uv, depth[v, u], K), uv


def points_to_depth(pts_cam: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
    """Z-buffer (N, 3) camera-frame points into an (H, W) float32 depth map (nearest pixel, 0 = empty)."""
    uv = np.round(project(pts_cam, K)).astype(np.int64)
    z = np.asarray(pts_cam)[:, 2]
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height) & (z > 0)
    depth = np.full((height, width), np.inf)
    np.minimum.at(depth, (uv[ok, 1], uv[ok, 0]), z[ok])
    depth[~np.isfinite(depth)] = 0.0
    return depth.astype(np.float32)
