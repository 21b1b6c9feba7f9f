"""FPFH of several radii in one pass (numba): Open3D's FPFH, value for value, at a fraction of its cost.

Open3D's ``compute_fpfh_feature`` (the reference: ``tests/stages/test_backends.py`` checks that both give
the same float32 values) runs one radius per call: for every support point it searches the neighbours
within the radius and computes the pair feature of each ordered pair, then sums the neighbours'
histograms. Here the pairs within the largest radius are found once, the pair feature of an unordered
pair is computed once (it is the same for both orders, see ``_pair_bins``), and every radius takes the
pairs closer than itself. The arithmetic follows Open3D's (FPFH of Rusu et al. 2009 with PCL's
conventions) so that the results are equal, not merely close:

- squared distances are summed as nanoflann does, ``((0 + dx^2) + dy^2) + dz^2`` of ``p_i - p_j``, and a
  neighbour is a point with squared distance ``< r * r`` (the point itself included);
- pair feature of ``(p1, n1, p2, n2)``: ``d = p2 - p1``; the source is the point whose normal makes the
  smaller angle with ``d`` (``acos |n . d| / |d|``); ``f2 = n_s . d / |d|`` (sign of the source's side),
  ``v = d x n_s / |d x n_s|``, ``w = n_s x v``, ``f1 = v . n_t``, ``f0 = atan2(w . n_t, n_s . n_t)``;
  a zero ``|d|`` or ``|d x n_s|`` gives the zero feature;
- SPFH: 3 x 11 bins, ``floor(11 (f0 + pi) / 2 pi)``, ``floor(11 (f + 1) / 2)`` clamped to [0, 10], each
  pair adding ``100 / (neighbours - 1)`` (repeated additions of one value: the sum depends on the count
  only);
- FPFH at a point: its neighbours' SPFH weighted by ``1 / d^2`` in increasing distance (zero distances
  skipped), each 11-bin block scaled to sum 100, plus the point's own SPFH.
"""
from __future__ import annotations

import math
import warnings

import numba
import numpy as np

NO_CACHE_WARNING = ("numba cannot cache the FPFH kernel (no writable cache folder beside {file} nor in the user's "
                    "cache): it is compiled again in every process (~10 s); set NUMBA_CACHE_DIR to a writable folder")


def _njit(fn):
    """``numba.njit`` with numba's on-disk cache; where numba finds no writable cache folder (it refuses
    ``cache=True`` then), compiled in every process instead, with a warning that says so and how to mend it."""
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError as exc:
        if "no locator available" not in str(exc):
            raise
        if not getattr(_njit, "warned", False):
            warnings.warn(NO_CACHE_WARNING.format(file=__file__), RuntimeWarning, stacklevel=2)
            _njit.warned = True
        return numba.njit(nogil=True)(fn)


@_njit
def _pairs_within(p: np.ndarray, r2: float):
    """All pairs ``i < j`` of ``p`` with squared distance (nanoflann's sum) ``< r2``: (i, j, d2) arrays."""
    n = p.shape[0]
    x = p[:, 0].copy()
    y = p[:, 1].copy()
    z = p[:, 2].copy()
    cap = max(1024, 32 * n)
    pi = np.empty(cap, np.int32)
    pj = np.empty(cap, np.int32)
    pd = np.empty(cap, np.float64)
    d2 = np.empty(n, np.float64)
    m = 0
    for i in range(n):
        for j in range(i + 1, n):
            e0 = x[i] - x[j]
            e1 = y[i] - y[j]
            e2 = z[i] - z[j]
            d2[j] = ((0.0 + e0 * e0) + e1 * e1) + e2 * e2
        if m + n > cap:
            cap = 2 * cap + n
            pi, pj, pd = _grown(pi, m, cap), _grown(pj, m, cap), _grown(pd, m, cap)
        for j in range(i + 1, n):
            if d2[j] < r2:
                pi[m] = i
                pj[m] = j
                pd[m] = d2[j]
                m += 1
    return pi[:m], pj[:m], pd[:m]


@_njit
def _grown(a, m, cap):
    b = np.empty(cap, a.dtype)
    b[:m] = a[:m]
    return b


@_njit
def _source_is_second(a1: float, a2: float):
    """(``acos |a1| > acos |a2|``, ``acos |a1| == acos |a2|``) without two acos per pair: acos decreases, so
    values farther apart than 1e-9 (acos then differs by more than 1e-9, far above its rounding) compare
    as their magnitudes; closer ones are compared through acos itself, as Open3D does."""
    b1 = abs(a1)
    b2 = abs(a2)
    if abs(b1 - b2) > 1e-9:
        return b1 < b2, False
    c1 = math.acos(min(b1, 1.0))  # |cos| just above 1 by rounding (d along a normal): the angle is 0,
    c2 = math.acos(min(b2, 1.0))  # as Open3D's own arithmetic has it (its |cos| does not exceed 1 there)
    return c1 > c2, c1 == c2


@_njit
def _clamp_bin(h: int) -> int:
    return 0 if h < 0 else (10 if h > 10 else h)


@_njit
def _pair_bins(p, nr, i, j, out):
    """Writes the 3 SPFH bins of the pair feature with ``i`` as the first point into ``out``; returns
    whether the pair is a tie (``acos`` equal for both normals), the one case in which the feature with
    ``j`` first differs (then computed separately). Otherwise both orders give the same feature: swapping
    the points negates ``d`` and both dot products, so the same normal is chosen as source with the same
    signed ``d``."""
    d0 = p[j, 0] - p[i, 0]
    d1 = p[j, 1] - p[i, 1]
    d2 = p[j, 2] - p[i, 2]
    nd = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    f0 = 0.0
    f1 = 0.0
    f2 = 0.0
    tie = False
    if nd != 0.0:
        a1 = (nr[i, 0] * d0 + nr[i, 1] * d1 + nr[i, 2] * d2) / nd
        a2 = (nr[j, 0] * d0 + nr[j, 1] * d1 + nr[j, 2] * d2) / nd
        swap, tie = _source_is_second(a1, a2)
        s, t = i, j
        f2 = a1
        if swap:
            s, t = j, i
            d0, d1, d2 = -d0, -d1, -d2
            f2 = -a2
        v0 = d1 * nr[s, 2] - d2 * nr[s, 1]
        v1 = d2 * nr[s, 0] - d0 * nr[s, 2]
        v2 = d0 * nr[s, 1] - d1 * nr[s, 0]
        vn = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        if vn == 0.0:
            f2 = 0.0
        else:
            v0, v1, v2 = v0 / vn, v1 / vn, v2 / vn
            w0 = nr[s, 1] * v2 - nr[s, 2] * v1
            w1 = nr[s, 2] * v0 - nr[s, 0] * v2
            w2 = nr[s, 0] * v1 - nr[s, 1] * v0
            f1 = v0 * nr[t, 0] + v1 * nr[t, 1] + v2 * nr[t, 2]
            f0 = math.atan2(w0 * nr[t, 0] + w1 * nr[t, 1] + w2 * nr[t, 2],
                            nr[s, 0] * nr[t, 0] + nr[s, 1] * nr[t, 1] + nr[s, 2] * nr[t, 2])
    out[0] = _clamp_bin(int(math.floor(11 * (f0 + math.pi) / (2.0 * math.pi))))
    out[1] = 11 + _clamp_bin(int(math.floor(11 * (f1 + 1.0) * 0.5)))
    out[2] = 22 + _clamp_bin(int(math.floor(11 * (f2 + 1.0) * 0.5)))
    return tie


@_njit
def _spfh(p, nr, r2s, pi, pj, pd):
    """SPFH of every point for every radius: (R, N, 33) float64, and the neighbour counts (R, N)."""
    n = p.shape[0]
    nrad = r2s.shape[0]
    counts = np.zeros((nrad, n, 33), np.int32)
    nn = np.ones((nrad, n), np.int64)  # the point itself
    bi = np.empty(3, np.int64)
    bj = np.empty(3, np.int64)
    for q in range(pi.shape[0]):
        i = pi[q]
        j = pj[q]
        if _pair_bins(p, nr, i, j, bi):
            _pair_bins(p, nr, j, i, bj)
        else:
            bj[:] = bi
        for r in range(nrad):
            if pd[q] < r2s[r]:
                nn[r, i] += 1
                nn[r, j] += 1
                for c in range(3):
                    counts[r, i, bi[c]] += 1
                    counts[r, j, bj[c]] += 1
    spfh = np.zeros((nrad, n, 33), np.float64)
    sums = np.empty(n, np.float64)  # sums[c] = inc added c times in a row (the sum depends on the count only)
    for r in range(nrad):
        for i in range(n):
            if nn[r, i] > 1:
                inc = 100.0 / (nn[r, i] - 1)
                top = counts[r, i].max()
                acc = 0.0
                sums[0] = 0.0
                for c in range(1, top + 1):
                    acc += inc
                    sums[c] = acc
                for h in range(33):
                    spfh[r, i, h] = sums[counts[r, i, h]]
    return spfh, nn


@_njit
def _neighbour_csr(n, at, pi, pj, pd):
    """The neighbour lists (CSR) of the points ``at`` only, from the pairs ``(pi, pj)`` at squared distances
    ``pd``: ``(start (n + 1,), neighbours, their squared distances)``."""
    want = np.zeros(n, np.bool_)
    want[at] = True
    start = np.zeros(n + 1, np.int64)  # neighbour lists (CSR) of the wanted points only
    for q in range(pi.shape[0]):
        if want[pi[q]]:
            start[pi[q] + 1] += 1
        if want[pj[q]]:
            start[pj[q] + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    fill = start[:-1].copy()
    nb = np.empty(start[n], np.int64)
    nd = np.empty(start[n], np.float64)
    for q in range(pi.shape[0]):
        i = pi[q]
        j = pj[q]
        if want[i]:
            nb[fill[i]] = j
            nd[fill[i]] = pd[q]
            fill[i] += 1
        if want[j]:
            nb[fill[j]] = i
            nd[fill[j]] = pd[q]
            fill[j] += 1
    return start, nb, nd


@_njit
def _fpfh_at(r2s, at, pi, pj, pd, spfh, nn):
    """FPFH at the points ``at``: (R, len(at), 33) float32."""
    n = spfh.shape[1]
    nrad = r2s.shape[0]
    start, nb, nd = _neighbour_csr(n, at, pi, pj, pd)
    out = np.zeros((nrad, at.shape[0], 33), np.float32)
    acc = np.empty(33, np.float64)
    for u in range(at.shape[0]):
        i = at[u]
        lo = start[i]
        d = nd[lo:start[i + 1]]
        order = np.argsort(d)
        for r in range(nrad):
            if nn[r, i] <= 1:
                continue
            acc[:] = 0.0
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            for k in range(order.shape[0]):
                dist = d[order[k]]
                if dist >= r2s[r]:
                    break
                if dist == 0.0:
                    continue
                h = spfh[r, nb[lo + order[k]]]
                for c in range(11):  # three independent sums, each in Open3D's order
                    v0 = h[c] / dist
                    v1 = h[c + 11] / dist
                    v2 = h[c + 22] / dist
                    s0 += v0
                    s1 += v1
                    s2 += v2
                    acc[c] += v0
                    acc[c + 11] += v1
                    acc[c + 22] += v2
            s0 = 100.0 / s0 if s0 != 0.0 else s0
            s1 = 100.0 / s1 if s1 != 0.0 else s1
            s2 = 100.0 / s2 if s2 != 0.0 else s2
            for c in range(33):
                out[r, u, c] = acc[c] * (s0 if c < 11 else (s1 if c < 22 else s2)) + spfh[r, i, c]
    return out


def fpfh_multi_radius(points: np.ndarray, normals: np.ndarray, radii: np.ndarray, at: np.ndarray) -> np.ndarray:
    """FPFH (33-D) at the support points ``at`` for each radius: (len(radii), len(at), 33) float32.

    ``points``/``normals``: (N, 3) float64 support cloud and its unit normals; ``radii``: (R,) > 0, mm;
    ``at``: indices into ``points``."""
    p = np.ascontiguousarray(points, dtype=np.float64)
    nr = np.ascontiguousarray(normals, dtype=np.float64)
    r = np.asarray(radii, dtype=np.float64).reshape(-1)
    r2s = r * r
    pi, pj, pd = _pairs_within(p, float(r2s.max()))
    spfh, nn = _spfh(p, nr, r2s, pi, pj, pd)
    return _fpfh_at(r2s, np.ascontiguousarray(at, dtype=np.int64), pi, pj, pd, spfh, nn)


def warm_up() -> None:
    """Compiles the kernels (or loads them from numba's on-disk cache) on a small cloud."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(16, 3))
    fpfh_multi_radius(p, p / np.linalg.norm(p, axis=1, keepdims=True), np.array([1.0, 2.0]), np.arange(4))
