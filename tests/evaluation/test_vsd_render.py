"""The VSD depth renderer reproduces the BOP toolkit's: depth sampled at pixel centres, planes
tight around the model box, every face drawn whatever its winding."""
from __future__ import annotations

import numpy as np
import pytest

from bopbench.core.mesh import Mesh
from bopbench.core.transforms import axis_angle_to_R
from bopbench.evaluation.vsd_render import (MIN_ZNEAR_MM, bbox_corners, clip_planes, get_vsd_renderer,
                                            render_depth_tight, two_sided)

W, H = 96, 72
# OpenGL samples pixel (i, j) at window position (i + 0.5, j + 0.5), i.e. at K-coordinates
# (i + 0.5, j + 0.5): the BOP toolkit's renderer does the same, and so must we.
OFF = 0.5
K = np.array([[110.0, 0.0, 47.3], [0.0, 112.0, 35.6], [0.0, 0.0, 1.0]])


def quad(size=900.0, flip=False) -> Mesh:
    s = size / 2
    v = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], dtype=np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)  # facing -z in model frame
    if flip:
        f = f[:, ::-1].copy()
    return Mesh(v, f, None, None)


def plane_depth(R, t):
    """Analytic z-depth of the plane {R p + t : p_z = 0} at every pixel's GL sample point."""
    u, v = np.meshgrid(np.arange(W, dtype=np.float64) + OFF, np.arange(H, dtype=np.float64) + OFF)
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    n = R[:, 2]
    return (n @ t) / (d @ n)


@pytest.fixture
def ren():
    return get_vsd_renderer(W, H)


def tilted_pose():
    return axis_angle_to_R(np.array([0.0, 1.0, 0.3]), 0.5), np.array([5.0, -3.0, 600.0])


class TestDepth:
    def test_depth_is_sampled_at_pixel_centres(self, ren):
        ren.add_mesh("q", two_sided(quad()))
        R, t = tilted_pose()
        c = bbox_corners(quad().vertices)
        d = render_depth_tight(ren, "q", R, t, K, c)
        want = plane_depth(R, t)
        inside = d > 0
        assert inside.mean() > 0.9
        # 16-bit depth over the box's depth range (~440 mm here): below 1e-2 mm
        assert np.abs(d[inside] - want[inside]).max() < 0.02

    def test_default_renderer_is_not_centre_sampled(self):
        # the point of vsd_renderer: the 4x multisampled default reads back one off-centre sample
        from bopbench.core.renderer import Renderer

        r = Renderer(W, H)
        r.add_mesh("q", two_sided(quad()))
        R, t = tilted_pose()
        d = r.render_depth("q", R, t, K)
        r.close()
        inside = d > 0
        assert np.median(np.abs(d[inside] - plane_depth(R, t)[inside])) > 0.05

    def test_closing_a_renderer_leaves_the_others_working(self):
        from bopbench.core.renderer import Renderer

        first = get_vsd_renderer(W, H)
        Renderer(8, 8).close()  # pyrender alone would terminate the EGL display shared by all
        assert first.is_alive() and get_vsd_renderer(W, H) is first
        first.add_mesh("q", two_sided(quad()))
        assert (first.render_depth("q", np.eye(3), np.array([0.0, 0, 500]), K) > 0).any()

    def test_a_closed_cached_renderer_is_replaced(self):
        get_vsd_renderer(W, H).close()
        again = get_vsd_renderer(W, H)
        assert again.is_alive()
        again.add_mesh("q", two_sided(quad()))
        assert (again.render_depth("q", np.eye(3), np.array([0.0, 0, 500]), K) > 0).any()

    def test_back_faces_are_drawn_when_two_sided(self, ren):
        R, t = np.eye(3), np.array([0.0, 0.0, 500.0])
        c = bbox_corners(quad().vertices)
        seen = []
        for flip in (False, True):
            ren.add_mesh(("one", flip), quad(flip=flip))
            ren.add_mesh(("two", flip), two_sided(quad(flip=flip)))
            seen.append((render_depth_tight(ren, ("one", flip), R, t, K, c) > 0).sum())
            d = render_depth_tight(ren, ("two", flip), R, t, K, c)
            assert (d > 0).all() and np.allclose(d, 500.0, atol=1e-3)
        assert sorted(seen) == [0, W * H]  # culled with one winding, drawn with the other


class TestClipPlanes:
    def test_planes_enclose_the_box(self):
        c = bbox_corners(np.array([[-10.0, -20, -30], [10, 20, 30], [0, 0, 0]]))
        assert c.shape == (8, 3)
        near, far = clip_planes(c, np.eye(3), np.array([0.0, 0, 400]))
        assert near == pytest.approx(370.0) and far == pytest.approx(430.0)

    def test_box_behind_the_camera_gets_a_positive_near_plane(self):
        c = bbox_corners(np.array([[-10.0, -10, -50], [10, 10, 50]]))
        near, far = clip_planes(c, np.eye(3), np.array([0.0, 0, 20]))
        assert near == MIN_ZNEAR_MM and far > near
