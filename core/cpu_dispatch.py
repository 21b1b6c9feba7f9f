"""Run this machine's numeric libraries as they run on other CPUs.

The libraries bopbench computes with choose their code per CPU at run time: numpy its SIMD
loops (``NPY_DISABLE_CPU_FEATURES`` turns groups off, down to the build's baseline), OpenBLAS its
kernels (``OPENBLAS_CORETYPE``), PyTorch its CPU capability (``ATEN_CPU_CAPABILITY``), numba its
target (``NUMBA_CPU_NAME``), Mesa's llvmpipe its vector width (``LP_NATIVE_VECTOR_WIDTH``) and
OpenCV its optimisations (``OPENCV_CPU_DISABLE``). Setting them emulates an older CPU, so that what
must not depend on the CPU (the synthetic dataset's bytes) can be checked on one machine, and what
may (the pipeline's last bits) can be measured. :data:`EMULATED_CPUS` names the settings the tests
and ``benchmarks/cross_cpu.py`` use; :func:`emulated_env` gives a process environment for one.
"""
from __future__ import annotations

import os

_NPY_ABOVE_V2 = "X86_V3 X86_V4 AVX512_ICL AVX512_SPR"
_NPY_ABOVE_V3 = "X86_V4 AVX512_ICL AVX512_SPR"
_OPENCV_ABOVE_SSE2 = "AVX512_SKX,AVX512_COMMON,AVX2,FMA3,AVX,POPCNT,SSE4_2,SSE4_1,SSSE3,SSE3"

# name -> environment variables. "native" sets nothing.
EMULATED_CPUS: dict[str, dict[str, str]] = {
    "native": {},
    # OpenBLAS's SSE3 kernels alone: what changed the generator's pose files before it used core.exactmath
    "openblas-prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    # an AVX2 machine (Haswell to Zen 4 without AVX-512): numpy's X86_V3 loops, OpenBLAS's Haswell kernels
    "x86-64-v3": {"NPY_DISABLE_CPU_FEATURES": _NPY_ABOVE_V3, "OPENBLAS_CORETYPE": "Haswell",
                  "ATEN_CPU_CAPABILITY": "avx2"},
    # the x86-64 floor: numpy's baseline (SSE4.2), OpenBLAS's SSE3 kernels, torch's default kernels, numba's
    # generic target, llvmpipe's 128-bit vectors, OpenCV without its SIMD optimisations
    "x86-64-baseline": {"NPY_DISABLE_CPU_FEATURES": _NPY_ABOVE_V2, "OPENBLAS_CORETYPE": "Prescott",
                        "ATEN_CPU_CAPABILITY": "default", "NUMBA_CPU_NAME": "generic",
                        "LP_NATIVE_VECTOR_WIDTH": "128", "OPENCV_CPU_DISABLE": _OPENCV_ABOVE_SSE2},
}

# Variables a machine may need set as they are (older OpenBLAS builds crash or compute wrong on some CPUs
# without them): an emulation never overrides one that is already set.
KEEP_IF_SET = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")


def emulated_env(name: str, base: dict[str, str] | None = None) -> dict[str, str]:
    """A copy of ``base`` (default: this process's environment) with the settings of
    ``EMULATED_CPUS[name]``; a variable of :data:`KEEP_IF_SET` already set keeps its value."""
    if name not in EMULATED_CPUS:
        raise ValueError(f"unknown emulated CPU {name!r}; choose from {', '.join(EMULATED_CPUS)}")
    env = dict(os.environ if base is None else base)
    for k, v in EMULATED_CPUS[name].items():
        if k in KEEP_IF_SET and env.get(k):
            continue
        env[k] = v
    return env


def describe() -> dict[str, str]:
    """What this process's libraries chose: numpy's enabled dispatch targets, OpenBLAS's kernel
    family, torch's CPU capability (each ``"?"`` where the library is missing)."""
    out: dict[str, str] = {}
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

        out["numpy"] = " ".join(t for t in __cpu_dispatch__ if __cpu_features__.get(t)) or "baseline"
    except ImportError:
        out["numpy"] = "?"
    try:
        from threadpoolctl import threadpool_info

        out["blas"] = ", ".join(f"{i.get('internal_api')} {i.get('architecture', '?')}" for i in threadpool_info()
                                if i.get("user_api") == "blas") or "?"
    except ImportError:
        out["blas"] = "?"
    try:
        import torch

        out["torch"] = torch.backends.cpu.get_cpu_capability()
    except ImportError:
        out["torch"] = "?"
    return out
