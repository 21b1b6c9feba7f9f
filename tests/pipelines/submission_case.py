"""A BOP19 submission made from the synthetic stand-ins, and the official checker's recorded verdict on it.

:func:`bench_like_outputs` writes, for each dataset, a results CSV where a bench puts it
(``OUT/<dataset>/<config>/<ensemble>/``): one row per target instance of ``test_targets_bop19.json``
with a pose drawn from a seeded generator and one time per image, so the files are the same bytes
on every machine. ``python tests/pipelines/submission_case.py BOP_ROOT`` (BOP_ROOT: the session's
``like_root``, i.e. ``generate_many(root, LIKE_NAMES, seed=0, preset="tiny", with_gt={"itodd": True})``)
makes the submission, runs the toolkit's ``scripts/check_results_bop19.py`` on its files with the
toolkit's own interpreter and records the verdict with the files' SHA-256 in ``submission_verdict.json``.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

DATASETS = ("lmo", "tless", "hb")  # HB as it ships: no test GT (a submission is how it gets a score)
CONFIG, ENSEMBLE = "freezev2-fast", ("tight", "bloated")
VERDICT_FILE = Path(__file__).with_name("submission_verdict.json")
TOOLKIT = Path("/work/bop_toolkit")
TOOLKIT_PYTHON = Path("/work/bop_toolkit_venv/bin/python")


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def bench_like_outputs(bop_root: Path, out: Path, datasets=DATASETS) -> dict[str, Path]:
    """Write each dataset's CSV where a bench of CONFIG × ENSEMBLE puts it; ``{dataset: csv}``."""
    from bopbench.datasets.bop import BopDataset
    from bopbench.datasets.results import write_results_csv
    from bopbench.datasets.types import Estimate
    from bopbench.pipelines.submit import bench_csv

    paths = {}
    for k, name in enumerate(datasets):
        ds = BopDataset.open(bop_root, name)
        rng = np.random.default_rng(k)
        est = []
        for t in sorted(ds.targets("localization"), key=lambda t: (t.scene_id, t.im_id, t.obj_id)):
            time_s = round(0.25 + 0.01 * t.im_id, 6)
            for _ in range(t.inst_count):
                est.append(Estimate(t.scene_id, t.im_id, t.obj_id, round(float(rng.uniform(0.1, 1)), 6),
                                    _rotation(rng), rng.uniform(-50, 50, 3) + [0, 0, 700], time_s))
        paths[name] = write_results_csv(bench_csv(out, ds, CONFIG, ENSEMBLE), est)
    return paths


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def toolkit_verdict(folder: Path, names: list[str]) -> dict[str, str]:
    """``{file: the checker's "Check msg"}`` of the toolkit's check_results_bop19.py on ``folder/names``."""
    import os
    import subprocess

    env = {**os.environ, "BOP_RESULTS_PATH": str(folder)}
    out = subprocess.run([str(TOOLKIT_PYTHON), str(TOOLKIT / "scripts" / "check_results_bop19.py"),
                          "--result_filenames", ",".join(names)], env=env, capture_output=True, text=True,
                         check=True, cwd=TOOLKIT)
    msgs = [line.split("Check msg: ", 1)[1].strip() for line in (out.stdout + out.stderr).splitlines()
            if "Check msg: " in line]
    return dict(zip(names, msgs))


def main(bop_root: Path, work: Path) -> None:
    import zipfile

    from bopbench.pipelines.submit import make_submission

    bench_like_outputs(bop_root, work / "out")
    sub = make_submission(bop_root, list(DATASETS), work / "out", CONFIG, ENSEMBLE, work / "submission")
    files = work / "files"
    with zipfile.ZipFile(sub.archive) as zf:
        zf.extractall(files)
    names = sorted(p.name for p in files.iterdir())
    verdict = toolkit_verdict(files, names)
    record = {"toolkit": "bop_toolkit scripts/check_results_bop19.py",
              "toolkit_commit": (TOOLKIT / "COMMIT_ID").read_text().strip(),
              "files": {n: {"sha256": sha256(files / n), "check_msg": verdict.get(n)} for n in names}}
    VERDICT_FILE.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
