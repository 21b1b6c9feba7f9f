"""Pareto front of (accuracy, speed) points, both to be maximised."""
from __future__ import annotations

import numpy as np


def pareto_front(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Indices of the points not dominated when maximising both coordinates.

    A point ``j`` dominates ``i`` when ``x[j] >= x[i]`` and ``y[j] >= y[i]`` with at least one
    strict inequality. Exact duplicates do not dominate each other (both stay on the front).

    Args:
        x: (N,) float, e.g. FPS.
        y: (N,) float, e.g. AR.

    Returns:
        (M,) int64 indices into ``x``/``y`` of the front, sorted by increasing ``x`` (so that
        ``y`` decreases along it); empty for empty input. Runs in O(N log N).
    """
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    y = np.asarray(y, dtype=np.float64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"pareto_front: x {x.shape} and y {y.shape} must have the same shape")
    if x.size == 0:
        return np.zeros(0, dtype=np.int64)
    # Sweep by decreasing x (ties: decreasing y). A point is on the front iff its y beats the
    # best y seen among points with strictly larger x, and it is the best y within its x tie.
    order = np.lexsort((-y, -x))
    front: list[int] = []
    best_y_larger_x = -np.inf
    i = 0
    n = order.size
    while i < n:
        j = i
        while j < n and x[order[j]] == x[order[i]]:
            j += 1
        group = order[i:j]
        top = y[group[0]]  # max y in this x-group (sorted by -y)
        if top > best_y_larger_x:
            front.extend(int(k) for k in group if y[k] == top)
        best_y_larger_x = max(best_y_larger_x, top)
        i = j
    return np.array(sorted(front, key=lambda k: (x[k], -y[k])), dtype=np.int64)
