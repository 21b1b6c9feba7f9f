"""core.exactmath: accurate, and the same bits whatever code paths the CPU's libraries take."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from bopbench.core import exactmath as em
from bopbench.core.cpu_dispatch import emulated_env
from bopbench.core.mesh import icosphere


def _ulps(got: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.abs(got - want) / np.spacing(np.maximum(np.abs(want), np.finfo(float).tiny))


class TestTrig:
    @pytest.mark.parametrize("lim", [1.0, 10.0, 1000.0, em.MAX_TRIG_ARG])
    def test_sin_cos_within_2_ulp_of_libm(self, lim):
        x = np.random.default_rng(0).uniform(-lim, lim, 20000)
        s, c = em.sincos(x)
        want_s = np.array([math.sin(v) for v in x])
        want_c = np.array([math.cos(v) for v in x])
        # away from the zeros, where an absolute error of 1 ulp of 1 is many ulp of the result
        ok_s, ok_c = np.abs(want_s) > 1e-3, np.abs(want_c) > 1e-3
        assert _ulps(s, want_s)[ok_s].max() <= 2 and _ulps(c, want_c)[ok_c].max() <= 2
        assert np.abs(s - want_s).max() <= 4e-16 * max(1.0, lim / 1e4) and np.abs(c - want_c).max() <= 4e-16 * max(1.0, lim / 1e4)

    def test_special_values(self):
        s, c = em.sincos([0.0, em.PI / 2, em.PI, -em.PI / 2, em.PI / 6])
        np.testing.assert_allclose(s, [0.0, 1.0, 0.0, -1.0, 0.5], atol=2e-16)
        np.testing.assert_allclose(c, [1.0, 0.0, -1.0, 0.0, math.sqrt(3) / 2], atol=2e-16)
        assert em.sin(0.0) == 0.0 and em.cos(0.0) == 1.0

    def test_out_of_range_is_refused(self):
        with pytest.raises(ValueError, match="must be <="):
            em.sincos([2e5])

    def test_atan2_within_4_ulp_and_quadrants(self):
        rng = np.random.default_rng(1)
        y = rng.normal(size=20000) * rng.choice([1e-3, 1.0, 1e3], 20000)
        x = rng.normal(size=20000)
        got = em.atan2(y, x)
        want = np.array([math.atan2(a, b) for a, b in zip(y, x)])
        assert _ulps(got, want).max() <= 4
        edge_y, edge_x = [0.0, 0.0, 1.0, -1.0, 1.0, -1.0], [0.0, -1.0, 0.0, 0.0, -1.0, -1.0]
        np.testing.assert_allclose(em.atan2(edge_y, edge_x), np.arctan2(edge_y, edge_x), atol=1e-15)

    def test_pi_parts_sum_to_pi_over_2(self):
        from decimal import Decimal, getcontext

        getcontext().prec = 60
        total = Decimal(em.PIO2_HI) + Decimal(em.PIO2_MID) + Decimal(em.PIO2_LO)
        assert abs(total - em._pi_decimal() / 2) < Decimal(10) ** -35
        n = 2.0 ** 20 - 1  # products with the quadrant count are exact up to 2^20 quadrants
        assert math.fsum([n * em.PIO2_HI]) == float(Decimal(n) * Decimal(em.PIO2_HI))


class TestProducts:
    def test_matmul_sums_in_increasing_order(self):
        rng = np.random.default_rng(2)
        a, b = rng.normal(size=(4, 5)), rng.normal(size=(5, 3))
        got = em.matmul(a, b)
        for i in range(4):
            for j in range(3):
                acc = a[i, 0] * b[0, j]
                for k in range(1, 5):
                    acc = acc + a[i, k] * b[k, j]  # Python floats: one rounding per operation
                assert got[i, j] == acc

    def test_matmul_shapes_like_numpy(self):
        rng = np.random.default_rng(3)
        A, B, v = rng.normal(size=(6, 3, 3)), rng.normal(size=(3, 4)), rng.normal(size=3)
        for x, y in ((A, B), (A[0], v), (v, A[0]), (A, A)):
            np.testing.assert_allclose(em.matmul(x, y), np.matmul(x, y), rtol=1e-13, atol=1e-13)
        with pytest.raises(ValueError, match="inner sizes"):
            em.matmul(B, B)

    def test_norm_and_normalize(self):
        v = np.array([[3.0, 4.0, 12.0], [0.0, 0.0, 2.0]])
        np.testing.assert_array_equal(em.norm(v), [13.0, 2.0])
        assert em.norm(v, keepdims=True).shape == (2, 1)
        np.testing.assert_allclose(em.norm(em.normalize(v)), 1.0, rtol=1e-15)

    def test_rotations_are_orthonormal(self):
        for R in (em.rot_z(0.7), em.axis_angle((1.0, 2.0, -0.5), 2.1)):
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-15)
            assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(em.axis_angle((0, 0, 3.0), 0.3), em.rot_z(0.3), atol=1e-16)

    def test_quantize(self):
        got = em.quantize([0.1234567891234, -1e-12, 2.5e-10, -3.0], 9)
        np.testing.assert_array_equal(got, [0.123456789, 0.0, 0.0, -3.0])
        assert not np.signbit(got[1])  # no -0.0 in the files


def test_icosphere():
    for sub, n in ((0, 12), (1, 42), (2, 162), (3, 642)):
        v, f = icosphere(sub)
        assert v.shape == (n, 3) and f.shape == (20 * 4 ** sub, 3)
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-15)
        # closed and wound outwards: every edge appears once in each direction, face normals point out
        edges = {(int(a), int(b)) for tri in f for a, b in zip(tri, np.roll(tri, -1))}
        assert len(edges) == 3 * len(f) and all((b, a) in edges for a, b in edges)
        n_f = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        assert np.all(np.einsum("ij,ij->i", n_f, v[f].mean(1)) > 0)


_DIGEST_CODE = """
import hashlib, numpy as np
from bopbench.core import exactmath as em
from bopbench.core.mesh import icosphere
x = np.random.default_rng(5).uniform(-300, 300, 50000)
A = np.random.default_rng(6).normal(size=(2000, 3)); R = em.axis_angle((0.3, -1.0, 0.2), 0.9)
parts = [*em.sincos(x), em.atan2(x[:-1], x[1:]), em.matmul(A, R.T), em.norm(A), icosphere(3)[0]]
print(hashlib.sha256(b"".join(np.ascontiguousarray(p).tobytes() for p in parts)).hexdigest())
print(hashlib.sha256((A @ R.T).tobytes()).hexdigest())  # the same product through BLAS
"""


def _digests(cpu: str) -> tuple[str, str]:
    out = subprocess.run([sys.executable, "-c", _DIGEST_CODE], env=emulated_env(cpu), capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    exact, blas = out.stdout.split()
    return exact, blas


def test_same_bits_under_emulated_cpus():
    """The same bits natively and with numpy's SIMD, OpenBLAS's kernels, torch's and numba's targets
    brought down to the x86-64 baseline, where numpy's own product through OpenBLAS changes."""
    import os

    exact, blas = _digests("native")
    # where this process already runs under an OpenBLAS core type (a machine that needs one, or the suite
    # run under an emulated CPU), the emulations keep it, and numpy's product cannot change
    blas_emulated = not os.environ.get("OPENBLAS_CORETYPE")
    for cpu in ("openblas-prescott", "x86-64-baseline"):
        exact_cpu, blas_cpu = _digests(cpu)
        assert exact_cpu == exact, cpu
        if blas_emulated:
            assert blas_cpu != blas, f"{cpu}: the emulation changed nothing in OpenBLAS; it tests nothing here"
