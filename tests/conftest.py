"""Test-wide settings: headless rendering, no GUI backends, no network-bound tracking."""
import os

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("MLFLOW_SERVER_ENABLE_JOB_EXECUTION", "false")

import fcntl  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402  (after the environment above, which must precede any rendering import)


@pytest.fixture(scope="session")
def shared_folder(request, tmp_path_factory):
    """``make(name, build)``: :func:`build_shared_folder` for the fixtures of any test folder."""
    return lambda name, build: build_shared_folder(request, tmp_path_factory, name, build)


def build_shared_folder(request, tmp_path_factory, name: str, build) -> Path:
    """A folder ``build(folder)`` fills once for the whole test session.

    Under pytest-xdist (``-n N``) the workers share it: the first to ask builds it in the
    session's common temporary folder under a file lock, the others wait and reuse it (a
    ``.done`` marker is written after a complete build, so an interrupted one is redone).
    """
    if not hasattr(request.config, "workerinput"):  # one process: its own temporary folder
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    base = tmp_path_factory.getbasetemp().parent  # common to this session's workers
    folder, done = base / name, base / f"{name}.done"
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            import shutil

            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.write_text("complete\n")
    return folder


@pytest.fixture
def synth_default(tiny_synth_root, tmp_path) -> Path:
    """``tmp_path/synth-default`` holding a copy of the session's tiny dataset: ``bench
    --synth-root`` there finds it current (tiny preset, seed 0) and does not generate it again."""
    import shutil

    root = tmp_path / "synth-default"
    shutil.copytree(Path(tiny_synth_root) / "synth", root / "synth")
    return root


@pytest.fixture(scope="session")
def tiny_synth_root(request, tmp_path_factory):
    """BOP_ROOT holding ``synth/`` (tiny preset, seed 0), generated once for the whole session.

    Shared by every test folder: treat it as read-only; a test that changes files copies
    ``synth/`` first.
    """
    from bopbench.datasets.synth import generate

    return build_shared_folder(request, tmp_path_factory, "tiny_synth",
                               lambda root: generate(root, seed=0, preset="tiny"))


@pytest.fixture(scope="session")
def like_root(request, tmp_path_factory):
    """BOP_ROOT holding every dataset ``bopbench synth --like NAME --preset tiny`` can write
    (LM-O, T-LESS, TUD-L, IC-BIN, ITODD, HB, YCB-V, HOPEv2, HANDAL; one rendering per image
    size), generated once for the session: HB as it ships (no test GT), ITODD with its GT (as
    ``--with-gt`` writes it) so that its evaluation (VSD delta 5 mm, 1280 px MSPD scaling) runs.
    Read-only: copy a dataset before changing it.
    """
    from bopbench.datasets.layouts import LIKE_NAMES
    from bopbench.datasets.synth import generate_many

    return build_shared_folder(request, tmp_path_factory, "like", lambda root: generate_many(
        root, list(LIKE_NAMES), seed=0, preset="tiny", with_gt={"itodd": True}))
