"""Geometric backend ``fpfh``: Open3D's Fast Point Feature Histograms (33-D, rotation invariant).

FPFH is computed by Open3D on the support cloud (neighbourhood = all support points within the
radius, no cap); a query point gets the descriptor of its nearest support point (exact when it
is one of them). Only those nearest support points' descriptors are computed (Open3D's
``indices`` argument: the SPFH of their neighbourhoods only), which gives the same values as
computing all of them. The support cloud is expected to have a uniform
density (the stages voxelise it at the same voxel size for the query model and the target),
so that query and target histograms are comparable. FPFH needs oriented normals (outward for
a model, towards the camera for a depth cloud); with ``normals=None`` they are estimated with
radius ``radius_mm / 3`` and oriented towards the origin.
"""
from __future__ import annotations

import numpy as np

from bopbench.core.errors import BackendError

from ..config import BackendConfig
from .base import GeometricBackend
from .pointcloud import _o3d_cloud, estimate_normals


class FPFHBackend(GeometricBackend):
    """33-D FPFH (three 11-bin histograms of Darboux-frame angles; Open3D scales each to sum to 200)."""

    name = "fpfh"
    dim = 33

    @classmethod
    def from_config(cls, cfg: BackendConfig) -> "FPFHBackend":
        return cls()

    def describe(self, points, normals, query_points, radius_mm):
        """See ``GeometricBackend.describe``; returns (M, 33) float32."""
        import open3d as o3d
        from scipy.spatial import cKDTree

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        q = np.asarray(query_points, dtype=np.float64).reshape(-1, 3)
        if len(q) == 0:
            return np.zeros((0, self.dim), np.float32)
        if len(pts) == 0:
            raise BackendError("fpfh.describe: the support cloud is empty")
        if not radius_mm > 0:
            raise BackendError(f"fpfh.describe: radius_mm must be > 0; got {radius_mm}")
        if normals is None:
            normals = estimate_normals(pts, radius_mm / 3.0, towards=np.zeros(3))
        pc = _o3d_cloud(pts, normals)
        _, j = cKDTree(pts).query(q)
        # only at the support points that are nearest to a query point (Open3D then computes the SPFH of
        # their neighbourhoods only): the same values as computing every support point's FPFH, faster
        used, inv = np.unique(j, return_inverse=True)
        feat = o3d.pipelines.registration.compute_fpfh_feature(
            pc, o3d.geometry.KDTreeSearchParamRadius(float(radius_mm)), used.tolist())
        data = np.asarray(feat.data, dtype=np.float32).T  # (len(used), 33)
        return np.ascontiguousarray(data[inv.reshape(-1)])
