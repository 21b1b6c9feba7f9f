"""The BOP ``time`` column: one run time per image, averaged over images."""
from __future__ import annotations

import numpy as np

from bopbench.core.errors import DataError

# Largest difference (s) between the times of two rows of one image (the toolkit's 0.001).
TIME_TOL_S = 0.001


def mean_time_per_image(scene_id: np.ndarray, im_id: np.ndarray, time_s: np.ndarray,
                        line: np.ndarray | None = None, path: object = "results") -> float:
    """Mean per-image time (s) as the BOP toolkit reports it, or -1.0.

    Rows with a negative time (-1 = unknown) make the whole mean unavailable (-1.0), as in the
    toolkit's ``check_consistent_timings``; the other rows of one image must agree within
    :data:`TIME_TOL_S`.

    Args:
        scene_id, im_id: (N,) int per row; time_s: (N,) float seconds per row.
        line: optional (N,) 1-based CSV line numbers, for the error message.
    Raises:
        DataError naming the image (and the lines) when two rows of it carry different times.
    """
    time_s = np.asarray(time_s, dtype=np.float64)
    if len(time_s) == 0:
        return -1.0
    known = time_s >= 0
    first: dict[tuple[int, int], int] = {}
    for i in np.flatnonzero(known).tolist():
        key = (int(scene_id[i]), int(im_id[i]))
        j = first.setdefault(key, i)
        if abs(time_s[j] - time_s[i]) > TIME_TOL_S:
            where = "" if line is None else f" (lines {int(line[j])} and {int(line[i])})"
            raise DataError(f"{path}: scene {key[0]} image {key[1]} has different times on its rows{where}: "
                            f"{time_s[j]} and {time_s[i]} s; BOP needs the same time (the whole image's "
                            "run time) on every row of an image")
    if not known.all():
        return -1.0
    return float(np.mean([time_s[i] for i in first.values()]))
