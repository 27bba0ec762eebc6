"""A decoded point cloud, the errors of decoding one, and the limit on points checked before any allocation."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ...converter import SkipInput
from ...limits import max_pixels


class CloudError(SkipInput, ValueError):
    """A cloud that cannot be decoded or projected: the input's (or bag message's) skip, counted under ``reason``."""


@dataclass
class Cloud:
    """Points in the sensor's frame (metres), as stored: NaN, ±inf and all-zero "no return" points included.

    ``points`` is (N, 3) float32 or float64 (the source's own precision); ``ring`` the per-point beam index
    (int64) where the cloud carries one, else None.
    """

    points: np.ndarray
    ring: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.points.ndim != 2 or self.points.shape[1] != 3:
            raise ValueError(f"points must be (N, 3), got {self.points.shape}")
        if self.ring is not None and self.ring.shape != (self.points.shape[0],):
            raise ValueError(f"ring has shape {self.ring.shape}, expected ({self.points.shape[0]},)")

    def __len__(self) -> int:
        return int(self.points.shape[0])


def max_points() -> int:
    """The most points one cloud may hold: the pixel limit (``--max-pixels``, 40 M by default), since each point
    becomes at most one pixel and a decoded point takes about what a decoded pixel does."""
    return max_pixels()


def check_point_count(n: int, where: str) -> None:
    """Refuse a cloud that declares more points than the limit, before anything is allocated for it."""
    if n < 0:
        raise CloudError("bad_cloud_size", f"{where}: a negative point count ({n})")
    if n > max_points():
        raise CloudError("too_many_points", f"{where}: {n:,} points are above the limit of {max_points():,} "
                                            "(--max-pixels)")
