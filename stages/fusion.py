"""PCA and the fused FreeZeV2 descriptor ``[norm(PCA(f_vis)), norm(f_geo)]`` (paper Eq. 1 and 2).

Fitted once on a query object's features and applied unchanged to every target of that object:
- visual: PCA to the total geometric dimension (``n_scales * geo_dim``) so both modalities
  have the same number of components (the paper's Eq. 1-2);
- geometric, per scale: with ``query.geo_pca`` (the default; not the paper's form, which reduces
  only the visual features) the backend's native descriptor is mapped to ``geo_dim`` by a
  mean-centred PCA fitted on the query (FPFH's 33 -> 32 drops the least-variance direction;
  GeDi's 32 -> 32 is a centred rotation, which changes cosines by the centring). Without it
  (``query.geo_pca = false``, the paper's form) the basis is the identity (:func:`identity_basis`:
  the descriptor as the backend gives it; its dimension must be ``geo_dim``).
  Each scale is L2-normalised, the scales concatenated and L2-normalised again (equal weight; the
  paper normalises the concatenation only, which is the same for GeDi, whose descriptors are unit
  vectors already).
The fused vector is ``[v, g] / sqrt(2)`` with ``v``, ``g`` unit vectors, hence unit norm: the
cosine similarity downstream is a dot product.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bopbench.core.errors import ConfigError


@dataclass(frozen=True, eq=False)
class PCABasis:
    """``y = (x - mean) @ components.T``; mean (D,), components (k, D) float32, rows orthonormal."""

    mean: np.ndarray
    components: np.ndarray

    def apply(self, x: np.ndarray) -> np.ndarray:
        """(N, D) -> (N, k) float32."""
        x = np.asarray(x, dtype=np.float32)
        return (x - self.mean) @ self.components.T


def fit_pca(x: np.ndarray, k: int, what: str = "features") -> PCABasis:
    """PCA of (N, D) samples to ``k`` components (sign fixed: largest |entry| positive).

    Raises ConfigError when ``k`` exceeds ``D`` (the fused dimension cannot be met).
    """
    x = np.asarray(x, dtype=np.float64)
    n, d = x.shape
    if k > d:
        raise ConfigError(f"fusion: cannot reduce {what} of dimension {d} to {k} components (need k <= {d})")
    mean = x.mean(axis=0)
    xc = x - mean
    comps = np.linalg.svd(xc, full_matrices=False)[2][:k] if n >= 2 else np.zeros((0, d))
    if len(comps) < k:  # fewer samples than components: complete with an orthonormal basis
        q, _ = np.linalg.qr(np.vstack([comps, np.eye(d)]).T)
        comps = q.T[:k]
    signs = np.sign(comps[np.arange(k), np.abs(comps).argmax(axis=1)])
    comps = comps * np.where(signs == 0, 1.0, signs)[:, None]
    return PCABasis(mean.astype(np.float32), comps.astype(np.float32))


def identity_basis(d: int, k: int, what: str = "features") -> PCABasis:
    """The basis that leaves (N, ``d``) descriptors as they are (mean 0, components the identity).

    Raises ConfigError when ``d != k``: without a PCA the descriptor must already have the fused dimension's share.
    """
    if d != k:
        raise ConfigError(f"fusion: query.geo_pca = false keeps {what} as they are, but their dimension {d} is not "
                          f"query.geo_dim = {k}; set query.geo_pca = true (a PCA to {k}) or query.geo_dim = {d}")
    return PCABasis(np.zeros(d, np.float32), np.eye(d, dtype=np.float32))


def l2n(x: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Row-wise L2 normalisation of (N, D); zero rows stay zero."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), eps)


def fused_features(vis: np.ndarray, geo_per_scale: list[np.ndarray], vis_pca: PCABasis, geo_pca: list[PCABasis]) -> np.ndarray:
    """(N, Dv) visual and per-scale (N, Dg) geometric descriptors -> (N, 2 * k_total) float32, unit norm."""
    v = l2n(vis_pca.apply(vis))
    g = l2n(np.concatenate([l2n(p.apply(f)) for p, f in zip(geo_pca, geo_per_scale)], axis=1))
    return (np.concatenate([v, g], axis=1) / np.sqrt(2.0)).astype(np.float32)
