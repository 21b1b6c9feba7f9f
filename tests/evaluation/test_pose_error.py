"""MSSD, MSPD and VSD: known answers, properties, and a naive per-symmetry reference."""
from __future__ import annotations

import numpy as np
import pytest

from bopbench.core.transforms import axis_angle_to_R, random_rotation
from bopbench.datasets.types import ObjectInfo
from bopbench.evaluation.pose_error import model_points, mspd, mspd_batch, mssd, mssd_batch
from bopbench.evaluation.vsd import depth_to_dist, sphere_projections_overlap, vsd_from_dist
from bopbench.evaluation.vsd_render import vsd
from bopbench.evaluation.symmetries import symmetry_transforms

K = np.array([[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]])


def box_points(sx=100.0, sy=60.0, sz=40.0, n=7) -> np.ndarray:
    """Points on the surface grid of an axis-aligned box centred at the origin (mm)."""
    g = np.stack(np.meshgrid(np.linspace(-sx / 2, sx / 2, n), np.linspace(-sy / 2, sy / 2, n),
                             np.linspace(-sz / 2, sz / 2, n), indexing="ij"), -1).reshape(-1, 3)
    on = (np.abs(np.abs(g) - [sx / 2, sy / 2, sz / 2]) < 1e-9).any(axis=1)
    return g[on]


def cylinder_points(r=30.0, h=80.0, n_ang=64, n_h=5) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi, n_ang, endpoint=False)
    z = np.linspace(-h / 2, h / 2, n_h)
    ring = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    return np.concatenate([np.column_stack([ring, np.full(n_ang, zz)]) for zz in z])


def naive_mssd(R_e, t_e, R_g, t_g, pts, syms):
    """The definition, one symmetry at a time (as the BOP toolkit's pose_error.mssd)."""
    pe = pts @ R_e.T + t_e
    return min(np.linalg.norm(pe - (pts @ (R_g @ S[:3, :3]).T + R_g @ S[:3, 3] + t_g), axis=1).max() for S in syms)


def naive_mspd(R_e, t_e, R_g, t_g, K, pts, syms):
    def proj(R, t):
        h = (pts @ R.T + t) @ K.T
        return h[:, :2] / h[:, 2:]

    pe = proj(R_e, t_e)
    return min(np.linalg.norm(pe - proj(R_g @ S[:3, :3], R_g @ S[:3, 3] + t_g), axis=1).max() for S in syms)


def obj(sym_disc=(), sym_cont=(), diameter=120.0) -> ObjectInfo:
    return ObjectInfo(1, diameter, np.zeros(3), np.zeros(3), [np.asarray(s, float).reshape(4, 4) for s in sym_disc],
                      [{"axis": np.asarray(a, float), "offset": np.zeros(3)} for a in sym_cont])


FLIP_X = np.diag([1.0, -1.0, -1.0, 1.0])  # 180 deg about x: a symmetry of an axis-aligned box


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def gt_pose(rng):
    return random_rotation(rng), np.array([rng.uniform(-80, 80), rng.uniform(-60, 60), rng.uniform(500, 900)])


class TestMssd:
    def test_gt_vs_gt_is_zero(self, rng):
        pts = box_points()
        R, t = gt_pose(rng)
        assert mssd(R, t, R, t, pts) == pytest.approx(0.0, abs=1e-9)

    @pytest.mark.parametrize("d", [0.5, 7.0, 42.0])
    def test_pure_translation_gives_its_length(self, rng, d):
        pts = box_points()
        syms = symmetry_transforms(obj(sym_disc=[FLIP_X]))
        R, t = gt_pose(rng)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        assert mssd(R, t + d * u, R, t, pts, syms) == pytest.approx(d, rel=1e-9)

    def test_discrete_symmetry_gives_zero(self, rng):
        pts = box_points()
        syms = symmetry_transforms(obj(sym_disc=[FLIP_X]))
        R, t = gt_pose(rng)
        R_e = R @ FLIP_X[:3, :3]
        assert mssd(R_e, t, R, t, pts, syms) == pytest.approx(0.0, abs=1e-9)
        assert mspd(R_e, t, R, t, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
        assert mssd(R_e, t, R, t, pts) > 10.0  # without the symmetry it is far off

    def test_continuous_symmetry_sample_gives_zero(self, rng):
        pts = cylinder_points()
        syms = symmetry_transforms(obj(sym_cont=[(0, 0, 1)]))
        R, t = gt_pose(rng)
        n = int(np.ceil(np.pi / 0.01))
        R_e = R @ axis_angle_to_R(np.array([0.0, 0, 1]), 37 * 2 * np.pi / n)  # the 37th sample
        assert mssd(R_e, t, R, t, pts, syms) == pytest.approx(0.0, abs=1e-8)
        assert mspd(R_e, t, R, t, K, pts, syms) == pytest.approx(0.0, abs=1e-8)

    def test_batch_equals_naive_reference_and_is_nonnegative(self, rng):
        pts = box_points()
        syms = symmetry_transforms(obj(sym_disc=[FLIP_X, np.diag([-1.0, 1.0, -1.0, 1.0])]))
        E = 12
        Rg = np.stack([random_rotation(rng) for _ in range(E)])
        tg = np.column_stack([rng.uniform(-50, 50, E), rng.uniform(-50, 50, E), rng.uniform(400, 900, E)])
        Re = np.stack([axis_angle_to_R(rng.normal(size=3), rng.uniform(0, 3)) @ r for r in Rg])
        te = tg + rng.normal(scale=30, size=(E, 3))
        got = mssd_batch(Re, te, Rg, tg, pts, syms)
        want = [naive_mssd(Re[i], te[i], Rg[i], tg[i], pts, syms) for i in range(E)]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)
        assert (got >= 0).all()

    def test_continuous_batch_equals_naive_reference(self, rng):
        pts = cylinder_points()
        syms = symmetry_transforms(obj(sym_disc=[FLIP_X], sym_cont=[(0, 0, 1)]))
        R, t = gt_pose(rng)
        Re = np.stack([axis_angle_to_R(rng.normal(size=3), a) @ R for a in (0.05, 0.4, 2.0)])
        te = t + rng.normal(scale=10, size=(3, 3))
        np.testing.assert_allclose(mssd_batch(Re, te, R, t, pts, syms),
                                   [naive_mssd(Re[i], te[i], R, t, pts, syms) for i in range(3)], rtol=1e-12)

    def test_bad_shapes_raise(self):
        with pytest.raises(ValueError, match="pts must be"):
            mssd(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), np.zeros((5, 2)))
        with pytest.raises(ValueError, match="syms must be"):
            mssd(np.eye(3), np.zeros(3), np.eye(3), np.zeros(3), box_points(), np.zeros((2, 3, 3)))
        with pytest.raises(ValueError, match="expected R"):
            mssd_batch(np.zeros((2, 3, 3)), np.zeros((3, 3)), np.eye(3), np.zeros(3), box_points())


class TestMspd:
    def test_gt_vs_gt_is_zero(self, rng):
        R, t = gt_pose(rng)
        assert mspd(R, t, R, t, K, box_points()) == pytest.approx(0.0, abs=1e-9)

    def test_translation_across_the_image_plane(self, rng):
        # a shift dx along the camera x axis moves each point's projection by fx dx / z
        pts = box_points()
        R, t = gt_pose(rng)
        dx = 3.0
        z = (pts @ R.T + t)[:, 2]
        expected = K[0, 0] * dx / z.min()
        assert mspd(R, t + [dx, 0, 0], R, t, K, pts) == pytest.approx(expected, rel=1e-9)

    def test_batch_equals_naive_reference_and_is_nonnegative(self, rng):
        pts = box_points()
        syms = symmetry_transforms(obj(sym_disc=[FLIP_X]))
        E = 10
        Rg = np.stack([random_rotation(rng) for _ in range(E)])
        tg = np.column_stack([rng.uniform(-50, 50, E), rng.uniform(-50, 50, E), rng.uniform(400, 900, E)])
        Re = np.stack([axis_angle_to_R(rng.normal(size=3), rng.uniform(0, 3)) @ r for r in Rg])
        te = tg + rng.normal(scale=30, size=(E, 3))
        got = mspd_batch(Re, te, Rg, tg, K, pts, syms)
        want = [naive_mspd(Re[i], te[i], Rg[i], tg[i], K, pts, syms) for i in range(E)]
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)
        assert (got >= 0).all()

    def test_model_points_are_reusable(self, rng):
        pts = box_points()
        mp = model_points(pts)
        R, t = gt_pose(rng)
        R_e = axis_angle_to_R(np.array([0.0, 1, 0]), 0.3) @ R
        want = naive_mspd(R_e, t, R, t, K, pts, [np.eye(4)])  # the independent reference, no symmetry
        assert want > 1.0  # a 0.3 rad error moves the box's corners by pixels
        assert mspd(R_e, t, R, t, K, mp) == pytest.approx(want, rel=1e-12)
        assert mspd(R_e, t, R, t, K, pts) == pytest.approx(want, rel=1e-12)


class TestVsdFromDist:
    def _square(self, shape=(20, 20), val=500.0, box=(5, 15, 5, 15)):
        d = np.zeros(shape)
        d[box[0]:box[1], box[2]:box[3]] = val
        return d

    def test_identical_is_zero(self):
        d = self._square()
        e = vsd_from_dist(d, d, d, 15.0, np.array([0.05, 0.2]), 100.0)
        np.testing.assert_array_equal(e, [0.0, 0.0])

    def test_disjoint_is_one(self):
        gt = self._square(box=(0, 5, 0, 5))
        est = self._square(box=(10, 15, 10, 15))
        test = gt + est
        np.testing.assert_array_equal(vsd_from_dist(est, gt, test, 15.0, [0.1], 100.0), [1.0])

    def test_step_cost_counts_pixels_beyond_tau(self):
        # est 10 mm behind gt on the same 100 pixels, within delta: all visible; cost 1 where
        # 10/100 >= tau
        gt = self._square()
        est = gt + 10.0 * (gt > 0)
        e = vsd_from_dist(est, gt, gt, 15.0, np.array([0.05, 0.1, 0.2]), 100.0)
        np.testing.assert_array_equal(e, [1.0, 1.0, 0.0])

    def test_nothing_visible_is_one(self):
        z = np.zeros((4, 4))
        np.testing.assert_array_equal(vsd_from_dist(z, z, z, 15.0, [0.1, 0.3], 100.0), [1.0, 1.0])

    def test_missing_depth_counts_as_visible_in_bop19_mode(self):
        gt = self._square()
        test = np.zeros_like(gt)  # no measurement anywhere
        e19 = vsd_from_dist(gt, gt, test, 15.0, [0.1], 100.0, visib_mode="bop19")
        e18 = vsd_from_dist(gt, gt, test, 15.0, [0.1], 100.0, visib_mode="bop18")
        np.testing.assert_array_equal(e19, [0.0])
        np.testing.assert_array_equal(e18, [1.0])  # nothing visible in bop18 mode

    def test_depth_to_dist_of_a_crop_equals_the_crop_of_the_full_image(self, rng):
        depth = rng.uniform(300, 900, size=(48, 64)).astype(np.float32)
        full = depth_to_dist(depth, K)
        crop = depth_to_dist(depth[10:30, 20:50], K, x0=20, y0=10)
        np.testing.assert_array_equal(crop, full[10:30, 20:50])
        # the principal point's pixel distance equals its depth
        cy, cx = 20, 30
        K2 = np.array([[500.0, 0, cx], [0, 500.0, cy], [0, 0, 1]])
        assert depth_to_dist(depth, K2)[cy, cx] == pytest.approx(float(depth[cy, cx]))

    def test_sphere_projection_overlap(self):
        assert sphere_projections_overlap(50.0, np.array([0, 0, 500.0]), np.array([60.0, 0, 500.0]))
        assert not sphere_projections_overlap(50.0, np.array([0, 0, 500.0]), np.array([300.0, 0, 500.0]))
        assert not sphere_projections_overlap(50.0, np.array([0, 0, 0.0]), np.array([0, 0, 500.0]))


@pytest.fixture(scope="module")
def scene(tiny_ds):
    """(dataset, scene_id, im_id, test depth mm, renderer with the models_eval meshes)."""
    from bopbench.evaluation.image_errors import depth_test_mm
    from bopbench.evaluation.vsd_render import two_sided, vsd_renderer

    sid = tiny_ds.scene_ids[0]
    iid = tiny_ds.image_ids(sid)[0]
    depth = depth_test_mm(tiny_ds, sid, iid)
    ren = vsd_renderer(depth.shape[1], depth.shape[0])  # not closed: that would end the shared EGL display
    for o in tiny_ds.obj_ids:
        ren.add_mesh(o, two_sided(tiny_ds.model_eval(o)))
    return tiny_ds, sid, iid, depth, ren


class TestVsdRendered:
    """VSD through the project's renderer on the tiny synthetic scene (real depth, occlusions)."""

    def test_gt_vs_gt_is_zero_for_every_instance(self, scene):
        ds, sid, iid, depth, ren = scene
        taus = np.arange(0.05, 0.51, 0.05)
        cam = ds.camera(sid, iid)
        for g in ds.gt(sid, iid):
            e = vsd(g.R, g.t, g.R, g.t, depth, cam.K, 15.0, taus, ren, g.obj_id, ds.objects[g.obj_id].diameter)
            np.testing.assert_array_equal(e, np.zeros(len(taus)))

    def test_shifted_pose_is_between_zero_and_one_and_monotone_in_tau(self, scene):
        ds, sid, iid, depth, ren = scene
        cam = ds.camera(sid, iid)
        g = ds.gt(sid, iid)[0]
        diam = ds.objects[g.obj_id].diameter
        taus = np.arange(0.05, 0.51, 0.05)
        e = vsd(g.R, g.t + [0, 0, 0.2 * diam], g.R, g.t, depth, cam.K, 15.0, taus, ren, g.obj_id, diam)
        assert ((e >= 0) & (e <= 1)).all()
        assert (np.diff(e) <= 1e-12).all()
        assert e[0] > 0.5 > e[-1]  # 0.2 d deep: wrong at tau 0.05, mostly right at tau 0.5
        far = vsd(g.R, g.t + [2000.0, 0, 0], g.R, g.t, depth, cam.K, 15.0, taus, ren, g.obj_id, diam)
        np.testing.assert_array_equal(far, np.ones(len(taus)))

    def test_cached_pair_scoring_equals_plain_vsd(self, scene):
        from bopbench.evaluation.vsd_render import PoseDistances

        ds, sid, iid, depth, ren = scene
        cam = ds.camera(sid, iid)
        taus = np.arange(0.05, 0.51, 0.05)
        cache = PoseDistances(ren, cam.K, depth)
        gts = ds.gt(sid, iid)
        for k, g in enumerate(gts):
            diam = ds.objects[g.obj_id].diameter
            R_e = axis_angle_to_R(np.array([0.3, 1.0, 0.2]), 0.15) @ g.R
            t_e = g.t + [8.0, -5.0, 12.0]
            plain = vsd(R_e, t_e, g.R, g.t, depth, cam.K, 15.0, taus, ren, g.obj_id, diam)
            cached = cache.vsd(cache.get(("e", k), g.obj_id, R_e, t_e), cache.get(("g", k), g.obj_id, g.R, g.t),
                               15.0, taus, diam)
            np.testing.assert_array_equal(plain, cached)
