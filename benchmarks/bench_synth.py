"""Synthetic dataset benchmark (``make perf``): how long `bopbench synth --preset default` takes.

1. The default preset (what `make bench` generates first), seed 0, in a temporary folder:
   wall and CPU seconds, seconds per image, and the ratio to the 2-minute budget.
2. The colour pass (objects + table, lit), side by side on the same views: the generator's
   single-sample renderer against a 4x-multisampled one (``core.renderer.get_renderer``).
3. Silhouettes (the unoccluded mask of every instance and the visible-instance label map), side
   by side on the same views: the generator's grouped depth passes
   (``synth_scenes._silhouettes``: instances with disjoint projected boxes share a pass) against
   one pass per instance (``Renderer.render(masks=True)``); the masks are checked equal.

Nothing is asserted except that both silhouette paths agree; numbers are printed.
"""
from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("EGL_PLATFORM", "surfaceless")

BUDGET_S = 120.0


def main() -> None:
    import numpy as np

    from bopbench.core.renderer import get_renderer
    from bopbench.datasets import synth
    from bopbench.datasets import synth_models as sm
    from bopbench.datasets import synth_scenes as ss

    tmp = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        w0, c0 = time.perf_counter(), time.process_time()
        path = synth.generate(tmp, seed=0, preset="default")
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        p = synth.PRESETS["default"]
        n_img = p.n_scenes * p.images_per_scene
        n_files = sum(1 for f in path.rglob("*") if f.is_file())
        print(f"default preset: {len(p.obj_ids)} objects, {n_img} images, {n_files} files "
              f"({os.cpu_count()} CPUs)")
        print(f"{'':<22} {'wall s':>8} {'CPU s':>8} {'s/image':>8} {'x budget':>9}")
        print(f"{'generate (default)':<22} {wall:>8.1f} {cpu:>8.1f} {wall / n_img:>8.2f} {wall / BUDGET_S:>9.2f}")

        # silhouettes: grouped passes vs one pass per instance, on the first scenes' views
        renderer = synth.generator_renderer()
        meshes = {oid: sm.build_mesh(sm.CATALOGUE_BY_ID[oid]) for oid in p.obj_ids}
        for oid, mesh in meshes.items():
            ss.upload_mesh(renderer, ("bench_synth", oid), mesh)
        K = ss.intrinsics()
        cases = []
        for scene_id in (1, 2, 3):
            rng = np.random.default_rng([0, 1, scene_id])
            obj_ids = synth._scene_objects(rng, p, scene_id)
            placements = ss.layout_scene(rng, obj_ids, meshes, sm.CATALOGUE_BY_ID)
            for view in ss.sample_views(rng, p.images_per_scene, placements):
                objects = [(("bench_synth", pl.obj_id), view.R_w2c @ pl.R_m2w, view.R_w2c @ pl.t_m2w + view.t_w2c)
                           for pl in placements]
                cases.append((objects, [pl.hull_world for pl in placements], view))
        msaa = get_renderer(ss.WIDTH, ss.HEIGHT)
        table = ss.table_mesh(0)
        for oid, mesh in meshes.items():
            ss.upload_mesh(msaa, ("bench_synth", oid), mesh)
        for r in (renderer, msaa):
            ss.upload_mesh(r, ("bench_synth", "table"), table)
        times = {}
        for name, r in (("4x MSAA", msaa), ("single-sample", renderer)):
            t0 = time.perf_counter()
            for o, _, v in cases:
                r.render(o + [(("bench_synth", "table"), v.R_w2c, v.t_w2c)], K, color=True, depth=True,
                         light_intensity=v.light_intensity, ambient=v.ambient, light_dir_cam=v.light_dir_cam)
            times[name] = time.perf_counter() - t0
        print(f"\ncolour pass of {len(cases)} views (objects + table):")
        print(f"{'':<22} {'wall s':>8} {'ms/view':>8} {'x MSAA':>8}")
        for name, t in times.items():
            print(f"{name:<22} {t:>8.2f} {1000 * t / len(cases):>8.1f} {t / times['4x MSAA']:>8.2f}")
        t0 = time.perf_counter()
        grouped = [ss._silhouettes(renderer, o, h, v, K) for o, h, v in cases]
        t_grouped = time.perf_counter() - t0
        t0 = time.perf_counter()
        naive = [renderer.render(o, K, color=False, depth=False, masks=True) for o, _, _ in cases]
        t_naive = time.perf_counter() - t0
        for (masks, label), ref in zip(grouped, naive):
            assert all(np.array_equal(a, b) for a, b in zip(masks, ref.masks, strict=True))
            assert np.array_equal(label, ref.visib_label)
        n_inst = sum(len(o) for o, _, _ in cases)
        print(f"\nsilhouettes of {len(cases)} views, {n_inst} instances (identical masks and labels):")
        print(f"{'':<22} {'wall s':>8} {'ms/view':>8} {'x naive':>8}")
        print(f"{'one pass per instance':<22} {t_naive:>8.2f} {1000 * t_naive / len(cases):>8.1f} {1.0:>8.2f}")
        print(f"{'grouped passes':<22} {t_grouped:>8.2f} {1000 * t_grouped / len(cases):>8.1f} "
              f"{t_grouped / t_naive:>8.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
