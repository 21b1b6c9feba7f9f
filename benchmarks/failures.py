"""Why poses fail: the loss classes of a run's ensembles per object (prints, never asserts).

    bopbench run --dataset lmo --bop-root ../shared/data/lmo-semireal --ensembles "sam;gt;sam,gt" --out OUT
    python benchmarks/failures.py OUT [--json out.json]

Every target of each ensemble under OUT (its ``evaluation.json``) in one class of
:mod:`bopbench.evaluation.loss_classes` (correct, the four kinds of wrong pose from a good mask, no mask),
which every evaluated run computes from the stages' cached records; this script only prints them.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="a `bopbench run --out` folder (or one ensemble's folder under it)")
    ap.add_argument("--json", help="write {ensemble folder: loss classes} here")
    a = ap.parse_args()

    from bopbench.evaluation.loss_classes import loss_table

    found = {}
    for path in sorted(Path(a.out).rglob("evaluation.json")):
        if "mlartifacts" in path.parts:  # MLflow's copies of the same files
            continue
        loss = json.loads(path.read_text()).get("loss_classes")
        if loss:
            found[str(path.parent)] = loss
    if not found:
        sys.exit(f"no evaluation.json with loss classes under {a.out}: run `bopbench run` with evaluation "
                 "(BOP19 localization, mssd among --metrics)")
    for where, loss in found.items():
        print(f"{where}: {loss['n_targets']} targets, MSSD < {loss['mssd_threshold']} x diameter, "
              f"good mask IoU >= {loss['good_mask_iou']}, mask ceiling {loss['mask_ceiling']:.3f}")
        print(loss_table(loss))
    if a.json:
        Path(a.json).write_text(json.dumps(found, indent=1))


if __name__ == "__main__":
    main()
