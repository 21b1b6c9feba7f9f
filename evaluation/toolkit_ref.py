"""Run the official BOP toolkit's evaluation scripts beside ours (reference for checks and benchmarks).

The toolkit is not a dependency: it lives outside the repository (a checkout with its own
virtual environment, its ``dataset_params.py`` taught the ``synth`` dataset) and is found
through two environment variables:

- ``BOP_TOOLKIT_DIR``: the checkout (holding ``scripts/eval_bop19_pose.py``);
- ``BOP_TOOLKIT_PYTHON``: the interpreter of its environment (numpy < 2, vispy, ...).

The scripts are run as they are, as subprocesses; their ``scores_bop19.json`` /
``scores_bop24.json`` is read back.
"""
from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ENV_DIR = "BOP_TOOLKIT_DIR"
ENV_PYTHON = "BOP_TOOLKIT_PYTHON"


@dataclass(frozen=True)
class Toolkit:
    """A usable toolkit set-up: checkout ``root`` and interpreter ``python``."""

    root: Path
    python: Path


def find_toolkit() -> tuple[Toolkit | None, str]:
    """``(Toolkit, "")`` if the environment points at a usable set-up, else ``(None, reason)``."""
    d, py = os.environ.get(ENV_DIR), os.environ.get(ENV_PYTHON)
    if not d or not py:
        return None, (f"the BOP toolkit is not set up: set {ENV_DIR} (a bop_toolkit checkout whose "
                      f"dataset_params.py knows 'synth') and {ENV_PYTHON} (its venv's python)")
    root, python = Path(d), Path(py)
    if not (root / "scripts" / "eval_bop19_pose.py").is_file():
        return None, f"{ENV_DIR}={root}: no scripts/eval_bop19_pose.py there"
    if not python.is_file():
        return None, f"{ENV_PYTHON}={python}: no such interpreter"
    params = root / "bop_toolkit_lib" / "dataset_params.py"
    if not params.is_file() or '"synth"' not in params.read_text(errors="replace"):
        return None, (f"{params}: does not know the dataset 'synth'; teach it (obj_ids from "
                      "models_eval/models_info.json, scene ids from test/, im_size from camera.json) "
                      "and add \"synth\": 15 to the vsd_deltas of scripts/eval_bop19_pose.py")
    return Toolkit(root, python), ""


def run_toolkit(tk: Toolkit, datasets_path: Path, results_csv: Path, task: str = "localization",
                workers: int = 1, renderer_type: str = "vispy", eval_dir: Path | None = None,
                timeout_s: float = 3600) -> dict:
    """Run ``eval_bop19_pose.py`` (localization) or ``eval_bop24_pose.py`` (detection).

    Args:
        datasets_path: BOP_ROOT holding the dataset folder.
        results_csv: ``<method>_<dataset>-<split>.csv``.
    Returns:
        the toolkit's final scores dict plus ``"seconds"`` (wall time of the whole run).
    Raises:
        RuntimeError with the tail of the toolkit's output when it fails.
    """
    results_csv = Path(results_csv).resolve()
    script = "eval_bop19_pose.py" if task == "localization" else "eval_bop24_pose.py"
    tmp = tempfile.TemporaryDirectory(prefix="bop_toolkit_eval_") if eval_dir is None else None
    eval_path = Path(tmp.name) if tmp is not None else Path(eval_dir)
    env = dict(os.environ)
    env.update(BOP_PATH=str(Path(datasets_path).resolve()), BOP_RESULTS_PATH=str(results_csv.parent),
               BOP_EVAL_PATH=str(eval_path), BOP_NUM_WORKERS=str(workers),
               PYOPENGL_PLATFORM="egl", EGL_PLATFORM="surfaceless",
               # the toolkit's scripts start their sub-steps as plain `python`
               PATH=f"{tk.python.parent}{os.pathsep}{env.get('PATH', '')}")
    cmd = [str(tk.python), str(tk.root / "scripts" / script), f"--renderer_type={renderer_type}",
           f"--result_filenames={results_csv.name}", f"--results_path={results_csv.parent}",
           f"--eval_path={eval_path}", f"--num_workers={workers}"]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(cmd, env=env, cwd=str(tk.root), capture_output=True, text=True, timeout=timeout_s)
        seconds = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"{script} failed (exit {proc.returncode}):\n{(proc.stdout + proc.stderr)[-3000:]}")
        name = "scores_bop19.json" if task == "localization" else "scores_bop24.json"
        scores_file = eval_path / results_csv.stem / name
        if not scores_file.is_file():
            raise RuntimeError(f"{script} wrote no {scores_file}:\n{(proc.stdout + proc.stderr)[-3000:]}")
        scores = json.loads(scores_file.read_text())
    finally:
        if tmp is not None:
            tmp.cleanup()
    scores["seconds"] = seconds
    scores["command"] = " ".join(cmd)
    return scores
