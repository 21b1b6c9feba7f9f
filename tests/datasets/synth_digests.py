"""The recorded digests of the tiny synthetic datasets (seed 0: ``synth`` and every ``--like``
layout), and their recorder.

``synth_digests.json`` beside this file holds the SHA-256 of every file ``bopbench synth --preset
tiny --seed 0`` writes (and ``--like NAME`` for each layout, as the ``like_root`` test fixture makes
them), the generator version, and the OpenGL implementation that rendered them. The generator
computes its geometry with :mod:`bopbench.core.exactmath`, so the files do not depend on the CPU;
rendered images (and what is derived from them: masks, depth, GT info, targets, detections) depend
on the OpenGL implementation (Mesa's version), so they are compared only where it is the recorded
one. Re-record after a generator change with::

    .venv/bin/python tests/datasets/synth_digests.py
"""
from __future__ import annotations

import hashlib
import json
import re
import sys
from pathlib import Path

DIGESTS = Path(__file__).with_name("synth_digests.json")
PRESET, SEED = "tiny", 0
# The ``like_root`` fixture's options (tests/conftest.py): ITODD with its GT, the others as they ship.
LIKE_WITH_GT = {"itodd": True}
# Files that only the scene geometry decides (not the renderer): compared on any OpenGL implementation.
GEOMETRY_ONLY = re.compile(r"^(models(_eval)?/.*|camera(_[a-z]+)?\.json|test[a-z_]*/\d{6}/scene_(gt|camera)\.json)$")


def file_digests(ds_path: Path) -> dict[str, str]:
    """``{path relative to the dataset folder: sha256}`` of every file under ``ds_path``."""
    return {str(p.relative_to(ds_path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(ds_path.rglob("*")) if p.is_file()}


def gl_implementation() -> str:
    """The OpenGL implementation without llvmpipe's vector width (which does not change its images:
    tests/datasets/test_synth_digests.py renders at 128 bits too)."""
    from bopbench.core.renderer import gl_driver

    return re.sub(r", \d+ bits", "", gl_driver())


def differing(got: dict[str, str], want: dict[str, str], same_renderer: bool) -> list[str]:
    """The files whose digests differ (or that only one side has); geometry files only when the
    renderer is another."""
    keys = set(got) | set(want)
    if not same_renderer:
        keys = {k for k in keys if GEOMETRY_ONLY.match(k)}
    return sorted(k for k in keys if got.get(k) != want.get(k))


def record(work: Path) -> dict:
    """Generate the datasets under ``work`` and return the document of ``synth_digests.json``."""
    from bopbench.datasets.layouts import LIKE_NAMES
    from bopbench.datasets.synth import GENERATOR_VERSION, generate, generate_many

    generate(work / "synth-root", seed=SEED, preset=PRESET)
    generate_many(work / "like-root", list(LIKE_NAMES), seed=SEED, preset=PRESET, with_gt=LIKE_WITH_GT)
    datasets = {"synth": file_digests(work / "synth-root" / "synth")}
    datasets.update({name: file_digests(work / "like-root" / name) for name in LIKE_NAMES})
    return {"generator_version": GENERATOR_VERSION, "preset": PRESET, "seed": SEED,
            "like_with_gt": LIKE_WITH_GT, "gl_implementation": gl_implementation(), "datasets": datasets}


if __name__ == "__main__":
    import os
    import tempfile

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    work = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="synth_digests_"))
    doc = record(work)
    DIGESTS.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"wrote {DIGESTS}: {sum(len(v) for v in doc['datasets'].values())} files of {len(doc['datasets'])} datasets")
