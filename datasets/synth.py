"""The embedded default dataset: a small synthetic BOP dataset named ``synth``, made on the spot.

``generate(out_dir, seed, preset)`` writes ``out_dir/synth/`` in the BOP layout::

    camera.json  dataset_info.md  test_targets_bop19.json  test_targets_bop24.json
    models/obj_000001.ply ... models_info.json         (binary PLY, mm, normals + vertex colours)
    models_eval/obj_000001.ply ... models_info.json    (the same shapes, coarser tessellation)
    test/000001/{rgb,depth,mask,mask_visib}/...  scene_gt.json  scene_gt_info.json  scene_camera.json
    detections/<segmenter>/<segmenter>_synth-test.json  (oracle, tight, bloated, noisy)

Objects are procedural (``synth_models``), scenes are rendered with the project renderer
(``synth_scenes``), detections come from simulated segmenters (``synth_segmenters``). The
output is a pure function of (seed, preset, GENERATOR_VERSION): the same bytes every time on
one software stack (the OpenGL rasteriser, e.g. Mesa's llvmpipe, decides the rendered pixels;
another driver or version may differ in edge pixels).
"""
from __future__ import annotations

import shutil
import threading
import uuid
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bopbench.core.errors import ConfigError, DataError
from bopbench.core.mesh import save_ply
from bopbench.datasets import synth_models as sm
from bopbench.datasets import synth_scenes as ss
from bopbench.datasets import synth_segmenters as sg
from bopbench.datasets.bop import image_path, mask_path, model_path, scene_dir
from bopbench.datasets.coco_gt import write_dataset_gt_coco
from bopbench.datasets.detections import write_detections
from bopbench.datasets.layouts import (DETECTIONS_DIR, EVAL_MODELS_DIR, LAYOUTS, LIKE_NAMES, SCENE_CAMERA_FILE,
                                       SCENE_GT_FILE, SCENE_GT_INFO_FILE, TARGETS_FILES, DatasetLayout, check_supported)
from bopbench.datasets.types import CameraParams, Target
from bopbench.datasets.writer import (write_camera_json, write_depth_png, write_mask_png, write_models_info,
                                      write_rgb, write_scene_camera, write_scene_gt, write_scene_gt_info,
                                      write_targets)

GENERATOR_VERSION = "5"
DATASET_NAME = "synth"
SPLIT = "test"
# mm per raw depth unit in the depth PNGs (0.1 mm: up to 6.5 m fits 16 bits)
DEPTH_SCALE = 0.1
# A BOP19 target counts instances with at least this visible fraction (as the BOP toolkit does).
TARGET_MIN_VISIB_FRACT = 0.1
SEGMENTER_NAMES = tuple(sg.SEGMENTERS)
# Tessellation step (mm) of the T-LESS-like models_reconst/ (a third copy, between models_cad and models_eval).
RECONST_STEP_MM = 3.0
_INFO_HEADER = "# bopbench synthetic dataset"


@dataclass(frozen=True)
class Preset:
    """Size of a generated dataset.

    obj_ids: catalogue objects used; n_scenes x images_per_scene test images; each scene shows
    ``objects_per_scene`` (min, max) distinct objects (all of them when None) plus
    ``extra_instances`` (min, max) more instances of one or two of them (scene 1 always has some).
    """

    name: str
    obj_ids: tuple
    n_scenes: int
    images_per_scene: int
    objects_per_scene: tuple | None
    extra_instances: tuple


PRESETS: dict[str, Preset] = {
    "tiny": Preset("tiny", (1, 2, 3), n_scenes=2, images_per_scene=3, objects_per_scene=None,
                   extra_instances=(1, 2)),
    "default": Preset("default", tuple(o.obj_id for o in sm.CATALOGUE), n_scenes=10, images_per_scene=5,
                      objects_per_scene=(5, 7), extra_instances=(0, 3)),
}


def _scene_objects(rng: np.random.Generator, preset: Preset, scene_id: int) -> list[int]:
    """The obj_id of every instance of a scene (an id repeated = several instances)."""
    ids = list(preset.obj_ids)
    if preset.objects_per_scene is not None:
        k = int(rng.integers(preset.objects_per_scene[0], preset.objects_per_scene[1] + 1))
        ids = sorted(int(x) for x in rng.choice(ids, size=min(k, len(ids)), replace=False))
    lo, hi = preset.extra_instances
    n_extra = int(rng.integers(max(lo, 2 if scene_id == 1 else 0), max(hi, 2) + 1))
    if n_extra:
        dup = [int(x) for x in rng.choice(ids, size=min(2, len(ids)), replace=False)]
        if scene_id == 1:
            dup = dup[:1]  # scene 1: several instances of one object
        ids += [dup[j % len(dup)] for j in range(n_extra)]
    return ids


def _prepare_out(out_dir: Path, name: str = DATASET_NAME) -> Path:
    out = Path(out_dir) / name
    if out.exists():
        info = out / "dataset_info.md"
        if not (info.is_file() and info.read_text(encoding="utf-8").startswith(_INFO_HEADER)):
            raise DataError(f"{out}: exists and is not a bopbench synthetic dataset (no dataset_info.md "
                            f"starting with '{_INFO_HEADER}'); remove it or choose another out_dir")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    return out


def _model_folders(layout: DatasetLayout | None) -> tuple[tuple[str, float], ...]:
    """``(folder, tessellation step mm)`` of the model folders to write: ``models/`` (fine) and
    ``models_eval/`` (coarse); T-LESS ``models_cad/`` (fine), ``models_eval/`` and a
    ``models_reconst/`` of its own (another tessellation: a different file, as the real ones differ)."""
    method = layout.models_dir if layout is not None else "models"
    folders = [(method, sm.MODEL_STEP_MM), (EVAL_MODELS_DIR, sm.EVAL_STEP_MM)]
    if layout is not None and layout.models_dir == "models_cad":
        folders.append((layout.models_folder("reconst"), RECONST_STEP_MM))
    return tuple(folders)


def _write_models(out: Path, preset: Preset, layout: DatasetLayout | None = None) -> tuple[dict, dict]:
    """Write the model folders; ``(meshes the scenes are rendered with, their models_info)``."""
    meshes, infos = {}, {}
    for i, (sub, step) in enumerate(_model_folders(layout)):
        infos[sub] = {}
        for oid in preset.obj_ids:
            obj = sm.CATALOGUE_BY_ID[oid]
            mesh = sm.build_mesh(obj, step)
            save_ply(model_path(out / sub, oid), mesh)
            infos[sub][oid] = sm.object_info(obj, mesh)
            if i == 0:
                meshes[oid] = mesh
        write_models_info(out / sub / "models_info.json", infos[sub])
    return meshes, infos[_model_folders(layout)[0][0]]


def _object_key(obj_id: int):
    return ("bopbench-synth", GENERATOR_VERSION, "obj", int(obj_id), sm.MODEL_STEP_MM)


def _table_key(variant: int):
    return ("bopbench-synth", GENERATOR_VERSION, "table", int(variant))


def _like_layout(like: str | None) -> DatasetLayout | None:
    if like is None:
        return None
    check_supported(like)
    if like not in LIKE_NAMES:
        raise ConfigError(f"synth --like {like!r}: unknown; known datasets: {', '.join(LIKE_NAMES)}")
    return LAYOUTS[like]


def _write_image(sdir: Path, im_id: int, rgb: np.ndarray, depth_mm: np.ndarray, layout: DatasetLayout | None) -> None:
    """The image in the layout's modality and format (ITODD: gray .tif + depth .tif; HANDAL .jpg)."""
    if layout is None:
        write_rgb(image_path(sdir, "rgb", im_id), rgb)
        write_depth_png(image_path(sdir, "depth", im_id), depth_mm, DEPTH_SCALE)
        return
    img = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if layout.modality == "gray" else rgb
    write_rgb(image_path(sdir, layout.modality, im_id, layout.image_ext), img)
    write_depth_png(image_path(sdir, "depth", im_id, layout.depth_ext), depth_mm, DEPTH_SCALE)


def generate(out_dir: Path, seed: int = 0, preset: str = "tiny", like: str | None = None,
             with_gt: bool | None = None) -> Path:
    """Write the synthetic BOP dataset ``synth`` under ``out_dir`` and return ``out_dir/synth``.

    Args:
        out_dir: the BOP root to write into (created if missing). An existing ``out_dir/synth``
            (``out_dir/<like>``) written by this generator is replaced; anything else there raises DataError.
        seed: scene layout, camera, noise and segmenter seed (models do not depend on it).
        preset: ``"tiny"`` (3 objects, 2 scenes x 3 images, seconds) or ``"default"``
            (9 objects, 10 scenes x 5 images).
        like: None, or a BOP dataset name (:data:`~bopbench.datasets.layouts.LIKE_NAMES`): write
            ``out_dir/<like>/`` in that dataset's shipped layout (split folder, camera file, model
            folders, modality and extensions, image size) and its detections as the challenge ships
            default detections, ``out_dir/detections/<segmenter>/<segmenter>_<like>-test_<uuid>.json``.
        with_gt: whether to write the test GT (``scene_gt.json``, ``scene_gt_info.json``, the
            masks). None: as the dataset ships, i.e. not for ITODD and HB (their test GT is not
            public), else yes. The targets files are always written.
    Returns:
        The dataset path ``out_dir/synth`` (``out_dir/<like>``).
    """
    return generate_many(out_dir, [like], seed, preset, with_gt)[0]


@dataclass
class _Target:
    """One dataset being written (the layout None = the embedded ``synth``)."""

    layout: DatasetLayout | None
    out: Path
    split: str
    infos: dict
    with_gt: bool


def _with_gt(layout: DatasetLayout | None, with_gt: bool | None) -> bool:
    if with_gt is None:
        return layout is None or layout.test_gt_public
    return bool(with_gt)


def generate_many(out_dir: Path, likes, seed: int = 0, preset: str = "tiny",
                  with_gt: bool | None | dict = None) -> list[Path]:
    """:func:`generate` for several layouts at once (``None`` in ``likes`` = the ``synth``
    dataset): the scenes are rendered once per image size and written in every layout of that
    size (LM-O, TUD-L, IC-BIN, HB and YCB-V share 640 x 480), so the bytes equal separate calls'.
    ``with_gt``: as :func:`generate`'s, or ``{name: bool | None}`` per dataset.
    Returns the dataset paths in the order of ``likes``."""
    if preset not in PRESETS:
        raise ConfigError(f"synth preset {preset!r} unknown; known presets: {', '.join(PRESETS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"synth seed must be a non-negative integer, got {seed!r}")
    seed = int(seed)
    p = PRESETS[preset]
    likes = list(dict.fromkeys(likes))
    layouts = {like: _like_layout(like) for like in likes}
    gt_of = {like: _with_gt(layouts[like], with_gt.get(like) if isinstance(with_gt, dict) else with_gt)
             for like in likes}
    groups: dict[tuple[int, int], list] = {}
    for like, lay in layouts.items():
        groups.setdefault(lay.image_size if lay is not None else (ss.WIDTH, ss.HEIGHT), []).append(like)
    paths = {}
    for size, names in groups.items():
        cam = ss.camera_of_size(*size)  # 640 x 480: exactly the embedded dataset's camera
        for n, path in zip(names, _generate_group(Path(out_dir), seed, p, [(layouts[n], gt_of[n]) for n in names],
                                                  cam)):
            paths[n] = path
    return [paths[n] for n in likes]


def _generate_group(out_dir: Path, seed: int, p: Preset, layouts: list, cam: "ss.SynthCamera") -> list[Path]:
    """Render the scenes once with ``cam`` and write them in each of ``layouts`` (``(layout, with_gt)``)."""
    targets = []
    for layout, with_gt in layouts:
        out = _prepare_out(out_dir, layout.name if layout is not None else DATASET_NAME)
        meshes, infos = _write_models(out, p, layout)
        write_camera_json(out / (layout.camera_file if layout is not None else "camera.json"), cam.K, cam.width,
                          cam.height, DEPTH_SCALE)
        targets.append(_Target(layout, out, layout.test_split if layout is not None else SPLIT, infos, with_gt))
    K = cam.K
    renderer = generator_renderer(cam.width, cam.height)
    for oid, mesh in meshes.items():  # the method's models: the same meshes in every layout
        ss.upload_mesh(renderer, _object_key(oid), mesh)

    targets19: list[Target] = []
    targets24: list[Target] = []
    detections = {seg: [] for seg in SEGMENTER_NAMES}
    n_inst = 0
    for scene_id in range(1, p.n_scenes + 1):
        rng = np.random.default_rng([seed, 1, scene_id])
        obj_ids = _scene_objects(rng, p, scene_id)
        placements = ss.layout_scene(rng, obj_ids, meshes, sm.CATALOGUE_BY_ID)
        views = ss.sample_views(rng, p.images_per_scene, placements, cam)
        variant = int(rng.integers(ss.N_TABLE_VARIANTS))
        if not renderer.has_mesh(_table_key(variant)):
            ss.upload_mesh(renderer, _table_key(variant), ss.table_mesh(variant))
        scene_gt, scene_info, scene_cam = {}, {}, {}
        for im_id, view in enumerate(views):
            img_rng = np.random.default_rng([seed, 2, scene_id, im_id])
            rv = ss.render_view(renderer, placements, view, K, _object_key, _table_key(variant), img_rng)
            for t in targets:
                sdir = scene_dir(t.out / t.split, scene_id)
                _write_image(sdir, im_id, rv.rgb, rv.depth_mm, t.layout)
                if t.with_gt:
                    for inst, (m, mv) in enumerate(zip(rv.masks, rv.masks_visib)):
                        write_mask_png(mask_path(sdir, im_id, inst), m)
                        write_mask_png(mask_path(sdir, im_id, inst, visib=True), mv)
            scene_gt[im_id] = rv.gt
            scene_info[im_id] = rv.gt_info
            scene_cam[im_id] = CameraParams(K=K, depth_scale=DEPTH_SCALE, R_w2c=view.R_w2c, t_w2c=view.t_w2c,
                                            width=cam.width, height=cam.height)
            n_inst += len(rv.gt)
            counts: dict[int, int] = {}
            for g, info in zip(rv.gt, rv.gt_info):
                if info.visib_fract >= TARGET_MIN_VISIB_FRACT:
                    counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
            targets19 += [Target(scene_id, im_id, oid, c) for oid, c in sorted(counts.items())]
            targets24.append(Target(scene_id, im_id))
            truth = sg.ImageTruth(scene_id, im_id, tuple(g.obj_id for g in rv.gt), tuple(rv.masks_visib),
                                  tuple(i.visib_fract for i in rv.gt_info), tuple(p.obj_ids))
            for seg in SEGMENTER_NAMES:
                detections[seg] += sg.simulate(seg, truth, seed)
        for t in targets:
            sdir = scene_dir(t.out / t.split, scene_id)
            if t.with_gt:
                write_scene_gt(sdir / SCENE_GT_FILE, scene_gt)
                write_scene_gt_info(sdir / SCENE_GT_INFO_FILE, scene_info)
            write_scene_camera(sdir / SCENE_CAMERA_FILE, scene_cam)
    for t in targets:
        write_targets(t.out / TARGETS_FILES["localization"], targets19)
        write_targets(t.out / TARGETS_FILES["detection"], targets24)
        for seg, dets in detections.items():
            if t.layout is None:
                write_detections(detections_path(t.out, seg), dets)
            else:
                write_detections(_fresh_like_detections_path(out_dir, t.layout, seg, seed, p.name), dets)
        _write_info(t.out, seed, p, t.infos, n_inst, len(targets24), {k: len(v) for k, v in detections.items()},
                    cam, t.layout, t.with_gt)
        if t.with_gt:  # the COCO GT of the BOP22 segmentation / 2D detection tasks
            write_dataset_gt_coco(t.out, t.split)
    return [t.out for t in targets]


def like_detections_path(bop_root: Path, like: str, segmenter: str, seed: int = 0, preset: str = "tiny") -> Path:
    """``BOP_ROOT/detections/<segmenter>/<segmenter>_<like>-test_<uuid>.json`` (uuid from the
    dataset, segmenter, seed and preset), where ``synth --like`` writes a segmenter's detections."""
    lay = LAYOUTS[like]
    run_id = uuid.uuid5(uuid.NAMESPACE_URL, f"bopbench-synth/{GENERATOR_VERSION}/{like}/{segmenter}/{seed}/{preset}")
    return Path(bop_root) / DETECTIONS_DIR / segmenter / lay.detection_file_name(segmenter, str(run_id))


def _fresh_like_detections_path(bop_root: Path, layout: DatasetLayout, segmenter: str, seed: int, preset: str) -> Path:
    """:func:`like_detections_path`, after removing this simulated segmenter's older files for
    the dataset (another seed or preset): one file per segmenter and dataset, never two."""
    path = like_detections_path(bop_root, layout.name, segmenter, seed, preset)
    for old in path.parent.glob(f"{layout.detection_prefix(segmenter)}_*.json"):
        old.unlink()
    return path


_local = threading.local()
_DEAD_RENDERERS: list = []  # never collected: a finaliser would end the EGL display of the live ones


def generator_renderer(width: int = ss.WIDTH, height: int = ss.HEIGHT):
    """The ``Renderer`` (width x height, default WIDTH x HEIGHT) the generator draws with, one per
    thread and size, kept for the
    life of the process like ``core.renderer.get_renderer``'s (closing one EGL renderer kills the
    others). Single-sample (``msaa=False``): every pixel of a mask and of the depth map is
    decided at its centre, as the BOP toolkit's own renderer does, and CPU rasterisers draw it
    2-3x faster than 4x multisampling. Re-render GT with it to reproduce the masks bit for bit."""
    table = getattr(_local, "renderers", None)
    if table is None:
        table = _local.renderers = {}
    r = table.get((width, height))
    if r is None or not r.is_alive():  # another renderer's close() ended the shared EGL display
        from bopbench.core.renderer import Renderer

        if r is not None:
            _DEAD_RENDERERS.append(r)
        r = table[(width, height)] = Renderer(width, height, msaa=False)
    return r


def is_current(dataset_path: Path, seed: int = 0, preset: str = "default") -> bool:
    """True if ``dataset_path`` (``out_dir/synth``) holds a complete dataset written by this
    generator version with this seed and preset, i.e. what ``generate`` would write again
    (read from its ``dataset_info.md``); False if absent, incomplete or made otherwise."""
    path = Path(dataset_path)
    info = path / "dataset_info.md"
    if not (info.is_file() and (path / f"{SPLIT}_targets_bop24.json").is_file()):
        return False
    lines = set(info.read_text(encoding="utf-8").splitlines())
    return {f"- generator: bopbench.datasets.synth version {GENERATOR_VERSION}", f"- seed: {int(seed)}",
            f"- preset: {preset}"} <= lines and all(detections_path(path, n).is_file() for n in SEGMENTER_NAMES)


def detections_path(dataset_path: Path, segmenter: str) -> Path:
    """``<dataset>/detections/<segmenter>/<segmenter>_synth-test.json``."""
    return Path(dataset_path) / "detections" / segmenter / f"{segmenter}_{DATASET_NAME}-{SPLIT}.json"


def _write_info(out: Path, seed: int, p: Preset, infos: dict, n_inst: int, n_images: int,
                n_dets: dict, cam: ss.SynthCamera, layout: DatasetLayout | None = None, with_gt: bool = True) -> None:
    K = cam.K
    like = [] if layout is None else [
        f"- layout: like {layout.name} (split {layout.test_split}, {layout.camera_file}, "
        f"{layout.modality}/*{layout.image_ext}, depth/*{layout.depth_ext}, models: "
        f"{', '.join(f for f, _ in _model_folders(layout))}); detections in ../detections/<segmenter>/"]
    lines = [
        _INFO_HEADER, "",
        f"- generator: bopbench.datasets.synth version {GENERATOR_VERSION}",
        f"- seed: {seed}", f"- preset: {p.name}", *like,
        f"- split: {layout.test_split if layout else SPLIT}: {p.n_scenes} scenes x {p.images_per_scene} images = "
        f"{n_images} images, {n_inst} annotated instances" + ("" if with_gt else " (GT files left out)"),
        f"- camera: {cam.width}x{cam.height}, fx={K[0, 0]:.10g} fy={K[1, 1]:.10g} cx={K[0, 2]:.10g} cy={K[1, 2]:.10g}, "
        f"depth_scale={DEPTH_SCALE} mm/unit",
        f"- views: elevation {ss.ELEVATION_DEG[0]:g}-{ss.ELEVATION_DEG[1]:g} deg, distance "
        f"{ss.DISTANCE_MM[0]:g}-{ss.DISTANCE_MM[1]:g} mm, every object whole in the image",
        f"- depth noise: sigma = {ss.DEPTH_NOISE_COEF:g} * z^2 mm, holes at depth edges, on dark surfaces "
        f"and speckles; range {ss.DEPTH_RANGE_MM[0]:g}-{ss.DEPTH_RANGE_MM[1]:g} mm",
        "", "## Objects (mm)", "",
        "| obj_id | name | kind | diameter | size | symmetries | description |",
        "|---|---|---|---|---|---|---|",
    ]
    for oid in p.obj_ids:
        o, i = sm.CATALOGUE_BY_ID[oid], infos[oid]
        sym = f"{len(i.symmetries_discrete)} discrete" + (", continuous" if i.symmetries_continuous else "")
        size = " x ".join(f"{s:.1f}" for s in i.size_xyz)
        lines.append(f"| {oid} | {o.name} | {o.kind} | {i.diameter:.2f} | {size} | {sym} | {o.description} |")
    lines += ["", "## Simulated segmenters (detections/<name>/<name>_synth-test.json)", ""]
    docs = {n: (sg.SEGMENTERS[n].__doc__ or "").strip().splitlines()[0] for n in SEGMENTER_NAMES}
    lines += [f"- `{n}`: {n_dets[n]} detections. {docs[n]}" for n in SEGMENTER_NAMES]
    (out / "dataset_info.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
