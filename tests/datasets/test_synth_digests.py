"""The tiny synthetic datasets are the recorded bytes, natively and under emulated CPUs.

The digests in ``synth_digests.json`` (see ``synth_digests.py``) were recorded on one machine; a
machine with another CPU must write the same files. Other CPUs are emulated here by making numpy,
OpenBLAS, PyTorch, numba, llvmpipe and OpenCV take the code paths they take on older CPUs
(:data:`bopbench.core.cpu_dispatch.EMULATED_CPUS`).
"""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
from synth_digests import DIGESTS, PRESET, SEED, differing, file_digests, gl_implementation

from bopbench.core.cpu_dispatch import EMULATED_CPUS, emulated_env

DOC = json.loads(DIGESTS.read_text())
NAMES = sorted(DOC["datasets"])


@pytest.fixture(scope="module")
def same_renderer():
    here = gl_implementation()
    if here != DOC["gl_implementation"]:
        print(f"OpenGL here is {here!r}, the digests were recorded with {DOC['gl_implementation']!r}: "
              "comparing the geometry files only")
    return here == DOC["gl_implementation"]


def test_recorded_with_this_generator():
    from bopbench.datasets.synth import GENERATOR_VERSION

    assert DOC["generator_version"] == GENERATOR_VERSION, (
        "the generator changed version since synth_digests.json was recorded: re-record it "
        "(python tests/datasets/synth_digests.py)")
    assert (DOC["preset"], DOC["seed"]) == (PRESET, SEED)


@pytest.mark.parametrize("name", NAMES)
def test_dataset_is_the_recorded_bytes(name, tiny_synth_root, like_root, same_renderer):
    path = (tiny_synth_root if name == "synth" else like_root) / name
    want = DOC["datasets"][name]
    got = file_digests(path)
    assert len(got) == len(want)
    bad = differing(got, want, same_renderer)
    assert not bad, f"{name}: {len(bad)} files differ from the recorded ones, e.g. {bad[:5]}"


def _synth_in_subprocess(out, env) -> None:
    code = ("import sys; from bopbench.pipelines.cli import main; "
            f"sys.exit(main(['synth', '--out', {str(out)!r}, '--preset', {PRESET!r}, '--seed', '{SEED}']))")
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]


@pytest.mark.parametrize("cpu", [c for c in EMULATED_CPUS if c != "native"])
def test_same_bytes_under_emulated_cpu(cpu, tmp_path, same_renderer):
    _synth_in_subprocess(tmp_path, emulated_env(cpu))
    got = file_digests(tmp_path / "synth")
    bad = differing(got, DOC["datasets"]["synth"], same_renderer)
    assert not bad, f"under {cpu} ({EMULATED_CPUS[cpu]}): {len(bad)} files differ, e.g. {bad[:5]}"
