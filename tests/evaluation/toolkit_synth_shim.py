"""Run one of the official BOP toolkit's scripts on a bopbench synthetic dataset, unchanged.

Run with the toolkit's interpreter, from its checkout::

    python toolkit_synth_shim.py DATASETS_PATH SCRIPT [ARGS...]

The toolkit's ``dataset_params`` lists the BOP datasets by name; a bopbench synthetic dataset
(``dataset_info.md`` starting ``# bopbench synthetic dataset``) is either named ``synth`` (unknown
to it: read with LM-O's classic layout) or named like the dataset whose layout it imitates
(``synth --like tless``: its obj_ids and scene ids differ). Before the script runs, this shim wraps
``get_split_params`` / ``get_model_params`` so that such a dataset gets its own scene ids (its split
folder), obj_ids (``models_eval/models_info.json``), image size (``camera.json``) and paths; every
other dataset is answered by the toolkit as it is. Nothing of the checkout is changed.
"""
from __future__ import annotations

import json
import os
import runpy
import sys

SYNTH_MARK = "# bopbench synthetic dataset"
STAND_IN = "lmo"  # the classic single-camera layout the name 'synth' is read with


def _is_synthetic(datasets_path: str, name: str) -> bool:
    p = os.path.join(datasets_path, name, "dataset_info.md")
    return os.path.isfile(p) and open(p, encoding="utf-8").read().startswith(SYNTH_MARK)


def _renamed(value, old: str, new: str):
    if isinstance(value, str):
        return value.replace(old, new)
    if isinstance(value, dict):
        return {k: _renamed(v, old, new) for k, v in value.items()}
    if isinstance(value, list):
        return [_renamed(v, old, new) for v in value]
    return value


def _teach(dataset_params) -> None:
    split_params, model_params = dataset_params.get_split_params, dataset_params.get_model_params

    def get_split_params(datasets_path, dataset_name, split, split_type=None):
        if not _is_synthetic(datasets_path, dataset_name):
            return split_params(datasets_path, dataset_name, split, split_type)
        known = dataset_name if dataset_name != "synth" else STAND_IN
        p = split_params(datasets_path, known, split, split_type)
        p = _renamed(p, os.path.join(datasets_path, known), os.path.join(datasets_path, dataset_name))
        split_dir = p["split_path"]
        p["scene_ids"] = sorted(int(d) for d in os.listdir(split_dir) if d.isdigit())
        if dataset_name == "synth":  # a --like layout has its model's image size already
            cam = json.load(open(os.path.join(datasets_path, dataset_name, "camera.json")))
            p["im_size"] = (int(cam["width"]), int(cam["height"]))
        return p

    def get_model_params(datasets_path, dataset_name, model_type=None):
        if not _is_synthetic(datasets_path, dataset_name):
            return model_params(datasets_path, dataset_name, model_type)
        known = dataset_name if dataset_name != "synth" else STAND_IN
        p = model_params(datasets_path, known, model_type)
        p = _renamed(p, os.path.join(datasets_path, known), os.path.join(datasets_path, dataset_name))
        info = os.path.join(datasets_path, dataset_name, "models_eval", "models_info.json")
        p["obj_ids"] = sorted(int(k) for k in json.load(open(info)))
        p["symmetric_obj_ids"] = []
        return p

    dataset_params.get_split_params = get_split_params
    dataset_params.get_model_params = get_model_params


def main() -> None:
    datasets_path, script, *args = sys.argv[1:]
    sys.path.insert(0, os.getcwd())
    os.environ["BOP_PATH"] = datasets_path  # read by the toolkit's config module at its import
    from bop_toolkit_lib import dataset_params

    _teach(dataset_params)
    sys.argv = [script, *args]
    runpy.run_path(script, run_name="__main__")


if __name__ == "__main__":
    main()
