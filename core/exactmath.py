"""Float64 arithmetic whose result bits are the same on every CPU.

numpy hands matrix products and the norm of a 1-D vector to BLAS, whose kernels OpenBLAS chooses
per CPU (with or without fused multiply-add, in other summation orders), and its transcendental
functions to per-CPU SIMD code (SVML on AVX-512 machines); glibc's libm has FMA variants too. The
last bits of their results differ from one machine to another, and a value written at full
precision (a GT pose in ``scene_gt.json``) then differs in its text.

Everything here is made of IEEE-754 basic operations only (``+ - * /``, ``sqrt``, ``rint``,
``floor``; each correctly rounded on every CPU and in every SIMD width), applied element by element
in a fixed order, never fused: the same inputs give the same bits everywhere. The synthetic
dataset generator computes its geometry with these functions, so its files are byte-identical on
every machine (tests/datasets/test_synth_digests.py checks it under emulated CPUs).

Accuracy: ``sin``/``cos`` within 2 ulp for |x| <= 1e5, ``atan2`` within 4 ulp (tests compare
with ``math``); products and norms are as accurate as naive summation.
"""
from __future__ import annotations

import math
from decimal import Decimal, localcontext

import numpy as np

# |x| up to which sin/cos reduce the argument accurately (n * PIO2_HI stays exact below 2^20 quadrants)
MAX_TRIG_ARG = 1.0e5


def _pi_decimal(digits: int = 60) -> Decimal:
    """pi to ``digits`` digits by Machin's formula, in exact decimal arithmetic."""
    with localcontext() as ctx:
        ctx.prec = digits + 10

        def arctan_inv(n: int) -> Decimal:  # arctan(1/n) by its Taylor series
            x = Decimal(1) / n
            total, term, k, n2 = x, x, 1, n * n
            while True:
                term /= -n2
                add = term / (2 * k + 1)
                if add == 0 or abs(add) < Decimal(10) ** -(digits + 5):
                    return total
                total += add
                k += 1

        return 4 * (4 * arctan_inv(5) - arctan_inv(239))


def _split(value: Decimal, bits: int) -> float:
    """``value`` rounded to a float with at most ``bits`` significant bits (so products with small
    integers are exact)."""
    f = float(value)
    m, e = math.frexp(f)
    return math.ldexp(math.floor(m * 2 ** bits) / 2 ** bits, e)


def _pio2_parts() -> tuple[float, float, float]:
    """pi / 2 as the sum of three floats of 33, 33 and 53 significant bits (Cody-Waite)."""
    with localcontext() as ctx:
        ctx.prec = 70
        rest = _pi_decimal() / 2
        hi = _split(rest, 33)
        rest -= Decimal(hi)
        mid = _split(rest, 33)
        rest -= Decimal(mid)
        return hi, mid, float(rest)


PIO2_HI, PIO2_MID, PIO2_LO = _pio2_parts()
PI = float(_pi_decimal())
TWO_OVER_PI = float(2 / _pi_decimal())
# Taylor coefficients (-1)^k / (2k+1)! and (-1)^k / (2k)!; enough terms for |r| <= pi/4 to 1e-20
_SIN_C = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(1, 11))
_COS_C = tuple((-1) ** k / math.factorial(2 * k) for k in range(1, 11))
# Taylor coefficients of atan, (-1)^k / (2k+1), for |u| <= tan(pi/8) to 1e-20
_ATAN_C = tuple((-1) ** k / (2 * k + 1) for k in range(1, 28))
_TAN_PI_8 = float(Decimal(2).sqrt() - 1)


def _horner(z: np.ndarray, coeffs: tuple[float, ...]) -> np.ndarray:
    """``c0 + z c1 + z^2 c2 + ...`` evaluated innermost first (fixed order, no fused operations)."""
    acc = np.full_like(z, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        acc = acc * z + c
    return acc


def _as_float_array(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def sincos(x) -> tuple[np.ndarray, np.ndarray]:
    """(sin x, cos x) of a float64 array (or scalar: 0-d arrays), |x| <= :data:`MAX_TRIG_ARG`."""
    x = _as_float_array(x)
    if np.any(np.abs(x) > MAX_TRIG_ARG):
        raise ValueError(f"exactmath.sincos: |x| must be <= {MAX_TRIG_ARG:g}, got {np.abs(x).max():g}")
    n = np.rint(x * TWO_OVER_PI)
    r = ((x - n * PIO2_HI) - n * PIO2_MID) - n * PIO2_LO
    z = r * r
    s = r + (r * z) * _horner(z, _SIN_C)
    c = 1.0 + z * _horner(z, _COS_C)
    q = np.mod(n, 4.0)
    sin = np.where(q == 0, s, np.where(q == 1, c, np.where(q == 2, -s, -c)))
    cos = np.where(q == 0, c, np.where(q == 1, -s, np.where(q == 2, -c, s)))
    return sin, cos


def sin(x) -> np.ndarray:
    """sin of a float64 array (see :func:`sincos`)."""
    return sincos(x)[0]


def cos(x) -> np.ndarray:
    """cos of a float64 array (see :func:`sincos`)."""
    return sincos(x)[1]


def _atan_unit(t: np.ndarray) -> np.ndarray:
    """atan(t) for 0 <= t <= 1: t > tan(pi/8) is reduced by atan t = pi/4 + atan((t-1)/(t+1))."""
    big = t > _TAN_PI_8
    u = np.where(big, (t - 1.0) / (t + 1.0), t)
    z = u * u
    a = u + (u * z) * _horner(z, _ATAN_C)
    return np.where(big, PI / 4 + a, a)


def atan2(y, x) -> np.ndarray:
    """The angle of (x, y) in (-pi, pi], like ``np.arctan2`` (atan2(0, 0) = 0)."""
    y, x = np.broadcast_arrays(_as_float_array(y), _as_float_array(x))
    ay, ax = np.abs(y), np.abs(x)
    hi, lo = np.maximum(ay, ax), np.minimum(ay, ax)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(hi > 0, lo / np.where(hi > 0, hi, 1.0), 0.0)
    a = _atan_unit(t)
    a = np.where(ay > ax, PI / 2 - a, a)
    a = np.where(x < 0, PI - a, a)
    return np.where(y < 0, -a, a)


def matmul(a, b) -> np.ndarray:
    """``a @ b`` (numpy's matmul semantics, broadcasting included) summed over the inner index in
    increasing order, one product at a time: ``((a0 b0 + a1 b1) + a2 b2) + ...``."""
    a, b = _as_float_array(a), _as_float_array(b)
    va, vb = a.ndim == 1, b.ndim == 1
    a2 = a[None, :] if va else a
    b2 = b[:, None] if vb else b
    k = a2.shape[-1]
    if b2.shape[-2] != k:
        raise ValueError(f"exactmath.matmul: inner sizes differ: {a.shape} @ {b.shape}")
    out = a2[..., :, 0:1] * b2[..., 0:1, :]
    for j in range(1, k):
        out = out + a2[..., :, j:j + 1] * b2[..., j:j + 1, :]
    if va:
        out = out[..., 0, :]
    if vb:
        out = out[..., 0]
    return out


def dot(a, b, axis: int = -1) -> np.ndarray:
    """Sum of ``a * b`` along ``axis`` (broadcast), in increasing index order."""
    p = np.moveaxis(_as_float_array(a) * _as_float_array(b), axis, -1)
    out = p[..., 0]
    for j in range(1, p.shape[-1]):
        out = out + p[..., j]
    return out


def norm(x, axis: int = -1, keepdims: bool = False) -> np.ndarray:
    """Euclidean norm along ``axis`` (a vector's length for 1-D input)."""
    out = np.sqrt(dot(x, x, axis=axis))
    return np.expand_dims(out, axis) if keepdims else out


def normalize(x, axis: int = -1) -> np.ndarray:
    """``x`` divided by its :func:`norm` along ``axis``."""
    return _as_float_array(x) / norm(x, axis=axis, keepdims=True)


def rot_z(angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about z."""
    s, c = (float(v) for v in sincos(angle_rad))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle(axis, angle_rad: float) -> np.ndarray:
    """(3, 3) rotation by ``angle_rad`` about ``axis`` (Rodrigues: I + sin a K + (1 - cos a) K^2)."""
    u = normalize(axis)
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    s, c = (float(v) for v in sincos(angle_rad))
    return np.eye(3) + s * K + (1.0 - c) * matmul(K, K)


def quantize(x, decimals: int) -> np.ndarray:
    """``x`` rounded to ``decimals`` decimal places: ``rint(x * 10^d) / 10^d`` (two correctly
    rounded operations, so the same bits everywhere); -0.0 becomes 0.0."""
    scale = float(10 ** decimals)
    return np.rint(_as_float_array(x) * scale) / scale + 0.0
