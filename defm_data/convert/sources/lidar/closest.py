"""The closest point per pixel: one min-reduction, so the result does not depend on the order of the points."""
from __future__ import annotations

import numpy as np


def closest_per_cell(cells: np.ndarray, values: np.ndarray, size: int) -> np.ndarray:
    """(size,) image of ``values``' dtype holding, in each cell, the smallest of the ``values`` that fall in it, 0
    where none do.

    ``cells`` are int indices in ``[0, size)``, ``values`` positive. A minimum is commutative and associative, so any
    permutation of the points gives the same bytes (no sort, whose order among equal keys numpy leaves open).
    """
    img = np.full(size, np.inf, values.dtype)
    np.minimum.at(img, cells, values)
    img[img == np.inf] = 0.0
    return img
