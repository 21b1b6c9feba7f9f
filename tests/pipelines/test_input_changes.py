"""Change one input file of a copied tiny dataset; exactly the nodes that read it recompute.

The real stages (FAST settings) on the ``tight`` ensemble, on a copy of the reference run's
cache (``real_ref``): an image's rgb, its depth or its camera entry reaches that image's
target features, matching, refinement and NMS only; an object model reaches its query
caching node and every candidate node of that object (and the NMS of their images), nothing
else. Every other node is read back, and the rows of the unchanged images are identical.
"""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
from pipelines_helpers import ONLINE, copy_cache, poses, ran

from bopbench.core.mesh import load_ply, save_ply
from bopbench.datasets.bop import BopDataset
from bopbench.datasets.layouts import SCENE_CAMERA_FILE
from bopbench.datasets.writer import write_depth_png, write_rgb, write_scene_camera
from bopbench.pipelines.run import run_benchmark


def _copy_dataset(real_ref, tmp_path) -> BopDataset:
    root = tmp_path / "bop"
    shutil.copytree(real_ref.opts.bop_root / "synth", root / "synth")
    return BopDataset.open(root, "synth")


def _rerun(real_ref, tmp_path, ds: BopDataset):
    opts = dataclasses.replace(real_ref.opts, bop_root=ds.root,
                               ensembles=[("tight",)], out_dir=tmp_path / "out", evaluate=False, track=False,
                               cache_dir=copy_cache(real_ref.opts.cache_dir, tmp_path / "cache"))
    return run_benchmark(opts)


def _image_nodes(ens, images) -> dict[str, set[str]]:
    """Stage → keys of the online nodes of ``images`` in ensemble result ``ens``."""
    out = {s: set() for s in ONLINE}
    for im, ik in ens.image_keys.items():
        if tuple(im) in images:
            for s, keys in ik.online().items():
                out[s] |= set(keys)
    return out


def _did_work(run, keys):
    """Those of ``keys`` whose node computed something (a skipped candidate's matching does not)."""
    return {k for k in keys if not run.metas[k].get("skipped")}


def _check_only(real_ref, run, images):
    """Exactly the online nodes of ``images`` ran, all with new keys."""
    ref = real_ref.run.results[0]
    new = run.results[0]
    r = ran(run)
    assert set(r) == set(ONLINE), set(r)
    want = _image_nodes(new, images)
    for s in ONLINE:
        assert set(r[s]) == _did_work(run, want[s]), s
        assert not set(r[s]) & ref.node_keys(s), s  # new content, new keys
    # the other images' nodes are the reference's, and so are their rows
    others = {tuple(im) for im in new.image_keys} - set(images)
    assert others
    for s in ONLINE:
        assert _image_nodes(new, others)[s] == _image_nodes(ref, others)[s], s
    keep = lambda rows: [e for e in rows if e[:2] in others]  # noqa: E731
    assert keep(poses(new.csv_path)) == keep(real_ref.poses["tight"])


def _first_image(ds):
    return sorted((s, i) for s in ds.scene_ids for i in ds.image_ids(s))[0]


@pytest.mark.timeout(400)
@pytest.mark.parametrize("what", ["rgb", "depth", "camera"])
def test_one_image_file_changed(real_ref, tmp_path, what):
    ds = _copy_dataset(real_ref, tmp_path)
    s, i = _first_image(ds)
    if what == "rgb":
        rgb = ds.rgb(s, i).copy()
        rgb[0, 0] ^= 1  # one pixel's lowest bit
        write_rgb(ds.image_file(s, i), rgb)
    elif what == "depth":
        depth = ds.depth_mm(s, i).copy()
        y, x = np.argwhere(depth > 0)[0]
        depth[y, x] += 1.0
        write_depth_png(ds.depth_file(s, i), depth, ds.camera(s, i).depth_scale)
    else:
        cams = dict(ds.scene_cameras(s))
        K = cams[i].K.copy()
        K[0, 2] += 0.5
        cams[i] = dataclasses.replace(cams[i], K=K)
        write_scene_camera(ds.scene_path(s) / SCENE_CAMERA_FILE, cams)
    run = _rerun(real_ref, tmp_path, BopDataset.open(ds.root, "synth"))
    _check_only(real_ref, run, {(s, i)})


@pytest.mark.timeout(400)
def test_one_model_changed(real_ref, tmp_path):
    ds = _copy_dataset(real_ref, tmp_path)
    ref = real_ref.run.results[0]
    per_obj: dict[int, set] = {}
    for im, ik in ref.image_keys.items():
        for c in ik.cands:
            per_obj.setdefault(c.obj_id, set()).add(tuple(im))
    # an object whose candidates lie in some of the images but not all of them
    obj = next(o for o, ims in sorted(per_obj.items()) if len(ims) < len(ref.image_keys))
    mesh = load_ply(ds.model_file(obj))
    v = mesh.vertices.copy()
    v[0] += 0.01  # mm
    save_ply(ds.model_file(obj), dataclasses.replace(mesh, vertices=v))
    run = _rerun(real_ref, tmp_path, BopDataset.open(ds.root, "synth"))
    r = ran(run)
    assert [run.metas[k]["unit"] for k in r["query_caching"]] == [obj]
    new = run.results[0]
    # every candidate node of the object recomputes (not only the first image's), the others do not
    for s in ("target_features", "matching", "refinement"):
        want = {getattr(c, s) for ik in new.image_keys.values() for c in ik.cands if c.obj_id == obj}
        assert set(r[s]) == _did_work(run, want), s
        assert not set(r[s]) & ref.node_keys(s), s
    nms_images = {tuple(run.metas[k]["unit"]) for k in r["nms"]}
    assert nms_images == per_obj[obj]
    others = {tuple(im) for im in new.image_keys} - per_obj[obj]
    keep = lambda rows: [e for e in rows if e[:2] in others]  # noqa: E731
    assert keep(poses(new.csv_path)) == keep(real_ref.poses["tight"])


@pytest.mark.timeout(400)
def test_another_run_seed_recomputes_only_the_seeded_stages(real_ref, tmp_path):
    """The run seed enters the keys of the stages that draw random numbers (matching) and of what
    depends on them; query caching and target features use none, so they come from the cache."""
    opts = dataclasses.replace(real_ref.opts, cfg=dataclasses.replace(real_ref.opts.cfg, seed=real_ref.opts.cfg.seed + 1),
                               ensembles=[("tight",)], out_dir=tmp_path / "out", evaluate=False, track=False,
                               cache_dir=copy_cache(real_ref.opts.cache_dir, tmp_path / "cache"))
    run = run_benchmark(opts)
    r = ran(run)
    assert "query_caching" not in r and "target_features" not in r and "ingestion" not in r, sorted(r)
    assert r["matching"] and r["refinement"] and r["nms"]
    assert not set(r["matching"]) & real_ref.run.results[0].node_keys("matching")


# -- the other inputs of the keys: detections, models_info, targets, the stages' code ---------------

def _rerun_with(real_ref, tmp_path, ds: BopDataset | None = None):
    return _rerun(real_ref, tmp_path, ds if ds is not None else BopDataset.open(real_ref.opts.bop_root, "synth"))


def _ingestion_key(real_ref, ds: BopDataset) -> str:
    """The key of the ``tight`` segmenter's ingestion node on ``ds`` (as the run computes it)."""
    from bopbench.pipelines.dag import ingestion_key

    return ingestion_key(ds, "tight", ds.default_detections("tight"), real_ref.opts.cfg)


def _check_exactly(real_ref, run, want: dict[str, set[str]], changed_images: set) -> None:
    """The nodes that computed are exactly ``want`` (stage → keys; a skipped candidate's matching
    does no work and counts as not run), every one of them a new key, and the rows of the
    images outside ``changed_images`` are the reference's."""
    ref = real_ref.run.results[0]
    r = {s: set(k) for s, k in ran(run).items()}
    want = {s: _did_work(run, k) for s, k in want.items() if _did_work(run, k)}
    assert r == want, {s: (len(r.get(s, ())), len(want.get(s, ()))) for s in set(r) | set(want)}
    for s in set(r) & set(ONLINE):
        assert not r[s] & ref.node_keys(s), s
    new = run.results[0]
    others = {tuple(im) for im in new.image_keys} - changed_images
    assert others
    assert {tuple(im) for im in new.image_keys} == {tuple(im) for im in real_ref.run.results[0].image_keys}
    keep = lambda rows: [e for e in rows if e[:2] in others]  # noqa: E731
    assert keep(poses(new.csv_path)) == keep(real_ref.poses["tight"])


def _object_nodes(run, obj: int) -> tuple[dict[str, set[str]], set]:
    """The online nodes that read object ``obj``'s query (its candidates' nodes and the NMS of
    their images), and those images."""
    new = run.results[0]
    want = {s: {c.key(s) for ik in new.image_keys.values() for c in ik.cands if c.obj_id == obj}
            for s in ("target_features", "matching", "refinement")}
    images = {tuple(im) for im, ik in new.image_keys.items() if any(c.obj_id == obj for c in ik.cands)}
    want["nms"] = {new.image_keys[im].nms for im in images}
    return want, images


def _partly_seen_object(real_ref) -> int:
    """An object whose candidates lie in some of the reference's images but not all of them."""
    ref = real_ref.run.results[0]
    per_obj: dict[int, set] = {}
    for im, ik in ref.image_keys.items():
        for c in ik.cands:
            per_obj.setdefault(c.obj_id, set()).add(tuple(im))
    return next(o for o, ims in sorted(per_obj.items()) if len(ims) < len(ref.image_keys))


@pytest.mark.timeout(400)
@pytest.mark.parametrize("what", ["diameter", "symmetries"])
def test_one_models_info_entry_changed(real_ref, tmp_path, what):
    """models_info.json's entry of one object (its diameter, or a symmetry added) enters that
    object's query key: its query caching and every node that reads that query recompute."""
    from bopbench.datasets.writer import write_models_info

    ds = _copy_dataset(real_ref, tmp_path)
    obj = _partly_seen_object(real_ref)
    objects = dict(ds.objects)
    info = objects[obj]
    if what == "diameter":
        objects[obj] = dataclasses.replace(info, diameter=info.diameter * 1.01)
    else:
        flip = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 degrees about the model's z axis
        objects[obj] = dataclasses.replace(info, symmetries_discrete=(*info.symmetries_discrete, flip))
    write_models_info(ds.eval_models_dir / "models_info.json", objects)
    run = _rerun_with(real_ref, tmp_path, BopDataset.open(ds.root, "synth"))
    (q,) = [k for k in ran(run).get("query_caching", [])]
    assert run.metas[q]["unit"] == obj
    want, images = _object_nodes(run, obj)
    _check_exactly(real_ref, run, {"query_caching": {q}, **want}, images)


@pytest.mark.timeout(400)
def test_one_detection_changed(real_ref, tmp_path):
    """One detection's score in the segmenter's file: that segmenter's ingestion recomputes, then
    only the candidate made of that detection (its three nodes) and its image's NMS."""
    from bopbench.datasets.detections import read_detections, write_detections

    ds = _copy_dataset(real_ref, tmp_path)
    s, i = _first_image(ds)
    path = ds.default_detections("tight")
    dets = read_detections(path)
    # the best-scored detection of an object of the first image: always among its candidates
    j = max((n for n, d in enumerate(dets) if (d.scene_id, d.image_id) == (s, i)), key=lambda n: dets[n].score)
    dets[j] = dataclasses.replace(dets[j], score=round(dets[j].score + 1e-3, 6))
    write_detections(path, dets)
    run = _rerun_with(real_ref, tmp_path, BopDataset.open(ds.root, "synth"))
    ref, new = real_ref.run.results[0], run.results[0]
    old = {c.digest for c in ref.image_keys[(s, i)].cands}
    (cand,) = [c for c in new.image_keys[(s, i)].cands if c.digest not in old]
    ing = _ingestion_key(real_ref, ds)
    want = {st: {cand.key(st)} for st in ("target_features", "matching", "refinement")}
    _check_exactly(real_ref, run, {"ingestion": {ing}, **want, "nms": {new.image_keys[(s, i)].nms}}, {(s, i)})


@pytest.mark.timeout(400)
def test_one_target_changed(real_ref, tmp_path):
    """One target's instance count in the targets file: ingestion recomputes (it keeps N + 1
    masks per target), the candidates that stay keep their nodes, and only that image's NMS
    (which keeps N poses) recomputes."""
    from bopbench.datasets.writer import write_targets

    ds = _copy_dataset(real_ref, tmp_path)
    s, i = _first_image(ds)
    targets = ds.targets_bop19()
    j = max((n for n, t in enumerate(targets) if (t.scene_id, t.im_id) == (s, i)),
            key=lambda n: targets[n].inst_count)
    assert targets[j].inst_count >= 2
    targets[j] = dataclasses.replace(targets[j], inst_count=targets[j].inst_count - 1)
    write_targets(ds.targets_file("localization"), targets)
    run = _rerun_with(real_ref, tmp_path, BopDataset.open(ds.root, "synth"))
    ref, new = real_ref.run.results[0], run.results[0]
    assert {c.digest for c in new.image_keys[(s, i)].cands} <= {c.digest for c in ref.image_keys[(s, i)].cands}
    ing = _ingestion_key(real_ref, ds)
    _check_exactly(real_ref, run, {"ingestion": {ing}, "nms": {new.image_keys[(s, i)].nms}}, {(s, i)})


# The stages whose code includes each edited module (their registry modules and what those import:
# pipelines/code_version.py), and what depends on them: nms imports refinement (it ranks by the
# refined score), refinement imports segmentation_ingestion (the candidate's mask record).
CODE_EDITS = {
    "bopbench.stages.nms": {"nms"},
    "bopbench.stages.refinement": {"refinement", "nms"},
    "bopbench.stages.segmentation_ingestion": {"ingestion", "refinement", "nms"},
}


@pytest.fixture
def edited_module(monkeypatch, tmp_path):
    """``edit(module)``: the code version sees ``module``'s source with one statement added (as if
    it had been edited between two runs; the installed file is not touched)."""
    import importlib.util

    from bopbench.pipelines import code_version as cv

    def edit(module: str) -> None:
        src = Path(importlib.util.find_spec(module).origin)
        copy = tmp_path / "edited" / src.name
        copy.parent.mkdir(exist_ok=True)
        copy.write_text(src.read_text(encoding="utf-8") + "\n_EDITED = 1\n", encoding="utf-8")
        closure = cv.module_closure

        def edited(roots):
            out = dict(closure(roots))
            if module in out:
                out[module] = copy
            return out

        monkeypatch.setattr(cv, "module_closure", edited)
        cv.code_version.cache_clear()

    yield edit
    cv.code_version.cache_clear()


@pytest.mark.timeout(400)
@pytest.mark.parametrize("module", sorted(CODE_EDITS))
def test_one_stage_code_edited(real_ref, tmp_path, edited_module, module):
    """A stage's code version changed: that stage's nodes and those downstream of it recompute,
    the nodes upstream are read back (a candidate keeps its nodes: its key is its content)."""
    edited_module(module)
    run = _rerun_with(real_ref, tmp_path)
    new = run.results[0]
    stages = CODE_EDITS[module]
    want: dict[str, set[str]] = {}
    for st in stages & set(ONLINE):
        want[st] = {k for ik in new.image_keys.values() for k in ik.online()[st]}
    if "ingestion" in stages:
        want["ingestion"] = {_ingestion_key(real_ref, BopDataset.open(real_ref.opts.bop_root, "synth"))}
    # the edit changes no computation: every row is the reference's
    _check_exactly(real_ref, run, want, set())
