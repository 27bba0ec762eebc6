"""``prepare_input`` cleans holes after a nearest resize (the cheap order): the same bits as on frames whose holes
were set to 0 first, for every kind of hole, crop mode, preset, size and a 360° range image."""
from __future__ import annotations

import numpy as np
import pytest

from defm_data.data.transforms import prepare_input


def _dirty(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = rng.uniform(0.1, 20, (h, w)).astype(np.float32)
    m = rng.random(f.shape)
    f[m < 0.05], f[(m > 0.05) & (m < 0.06)], f[(m > 0.06) & (m < 0.07)], f[(m > 0.07) & (m < 0.08)] = \
        0, np.nan, -3, np.inf
    return f


@pytest.mark.parametrize("shape", [(48, 64), (16, 512), (20, 20)])
@pytest.mark.parametrize("mode", ["resize", "center_crop"])
def test_late_cleaning_gives_the_bits_of_cleaning_first(shape, mode):
    dirty = [_dirty(*shape, s) for s in range(3)]
    before = [d.copy() for d in dirty]
    clean = [np.where(np.isfinite(d) & (d > 0), d, np.float32(0)) for d in dirty]
    for preset in ("paper", "defm"):
        for size in (14, (8, 32), 56):
            a = prepare_input(dirty, size, preset, mode=mode)
            b = prepare_input(clean, size, preset, mode=mode)
            assert a.numpy().tobytes() == b.numpy().tobytes(), (preset, size)
    for d, b in zip(dirty, before):  # the caller's frames are left as they were
        np.testing.assert_array_equal(d, b)
