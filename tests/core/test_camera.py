import numpy as np

from bopbench.core import camera


K = camera.K_from_fxfy(572.4, 573.6, 325.3, 242.0)


def test_project_backproject_roundtrip():
    rng = np.random.default_rng(0)
    pts = np.c_[rng.uniform(-200, 200, (100, 2)), rng.uniform(300, 1500, 100)]
    uv = camera.project(pts, K)
    assert np.allclose(camera.backproject(uv, pts[:, 2], K), pts)


def test_depth_to_points_reprojects_to_pixels():
    rng = np.random.default_rng(1)
    depth = rng.uniform(400, 900, (48, 64)).astype(np.float32)
    depth[5:9, 10:20] = 0  # holes
    mask = np.zeros_like(depth, dtype=bool)
    mask[2:40, 3:60] = True
    pts, uv = camera.depth_to_points(depth, K, mask)
    assert len(pts) == int((mask & (depth > 0)).sum())
    assert np.allclose(camera.project(pts, K), uv)
    assert np.allclose(pts[:, 2], depth[uv[:, 1], uv[:, 0]])


def test_points_to_depth_zbuffer():
    pts = np.array([[0.0, 0.0, 500.0], [0.0, 0.0, 400.0], [50.0, 0.0, 600.0]])
    d = camera.points_to_depth(pts, K, 640, 480)
    u, v = np.round(camera.project(pts[:1], K)[0]).astype(int)
    assert d[v, u] == 400.0  # nearest wins
    assert (d > 0).sum() == 2
