"""Symmetry transformations (as the toolkit builds them) and the per-image time column."""
from __future__ import annotations

import math

import numpy as np
import pytest

from bopbench.core.errors import DataError
from bopbench.datasets.types import ObjectInfo
from bopbench.evaluation.symmetries import symmetry_transforms
from bopbench.evaluation.timing import mean_time_per_image


def info(disc=(), cont=()):
    return ObjectInfo(1, 100.0, np.zeros(3), np.zeros(3), [np.asarray(d, float) for d in disc], list(cont))


class TestSymmetryTransforms:
    def test_identity_only(self):
        np.testing.assert_array_equal(symmetry_transforms(info()), np.eye(4)[None])

    def test_discrete_set_starts_with_identity(self):
        flip = np.diag([1.0, -1.0, -1.0, 1.0])
        S = symmetry_transforms(info(disc=[flip]))
        assert S.shape == (2, 4, 4)
        np.testing.assert_array_equal(S[0], np.eye(4))
        np.testing.assert_array_equal(S[1], flip)

    def test_continuous_sampling_count_and_fixed_axis(self):
        offset = np.array([5.0, -3.0, 0.0])
        S = symmetry_transforms(info(disc=[np.diag([1.0, -1.0, -1.0, 1.0])],
                                     cont=[{"axis": np.array([0.0, 0.0, 2.0]), "offset": offset}]))
        n = math.ceil(math.pi / 0.01)
        assert S.shape == (2 * n, 4, 4)
        np.testing.assert_allclose(S[0], np.eye(4), atol=1e-15)
        R, t = S[:n, :3, :3], S[:n, :3, 3]
        np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), (n, 3, 3)), atol=1e-12)
        # points on the axis stay where they are
        p = offset + np.array([0, 0, 17.0])
        np.testing.assert_allclose(R @ p + t, np.broadcast_to(p, (n, 3)), atol=1e-9)
        # consecutive samples differ by 2 pi / n about the axis
        ang = math.degrees(math.acos((np.trace(R[1]) - 1) / 2))
        assert ang == pytest.approx(360.0 / n, rel=1e-9)


class TestMeanTime:
    def test_mean_over_images_not_rows(self):
        sc, im = np.array([1, 1, 1, 2]), np.array([0, 0, 1, 0])
        assert mean_time_per_image(sc, im, np.array([0.5, 0.5, 1.0, 2.0])) == pytest.approx((0.5 + 1.0 + 2.0) / 3)

    def test_unknown_time_gives_minus_one(self):
        assert mean_time_per_image(np.array([1, 1]), np.array([0, 1]), np.array([0.5, -1.0])) == -1.0
        assert mean_time_per_image(np.zeros(0), np.zeros(0), np.zeros(0)) == -1.0

    def test_different_times_in_one_image_name_the_lines(self):
        with pytest.raises(DataError, match=r"res\.csv: scene 3 image 7 .*lines 2 and 4"):
            mean_time_per_image(np.array([3, 3, 3]), np.array([7, 8, 7]), np.array([0.5, 0.1, 0.6]),
                                np.array([2, 3, 4]), "res.csv")
