"""The encoder-free ``thumbnail`` descriptor: copies and depth-specific near-copies stay near cosine 1, other
scenes fall lower; holes, scale and flat frames behave as documented."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from defm_data.convert.sources.synth import render
from defm_data.curate.thumbnail import thumbnail, thumbnails


def _near_copies(a: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    h, w = a.shape
    holes = a.copy()
    holes[rng.random(a.shape) < 0.05] = 0
    crop = a[h // 40:h - h // 40, w // 40:w - w // 40]
    return {"copy": a.copy(),
            "2 mm noise": np.where(a > 0, a + rng.normal(0, 0.002, a.shape).astype(np.float32), 0),
            "5 % holes": holes,
            "+3 % scale": a * 1.03,
            "-3 % scale": a * 0.97,
            "5 % crop rescaled back": cv2.resize(crop, (w, h), interpolation=cv2.INTER_NEAREST),
            "moved by one pixel": np.roll(a, 1, axis=1)}


@pytest.mark.parametrize("regime", ["tabletop", "rooms", "outdoor"])
def test_near_copies_stay_near_one_and_other_scenes_fall_lower(regime):
    rng = np.random.default_rng(1)
    a = render(3, regime, 5).depth
    t = thumbnail(a)
    assert t.dtype == np.float32 and t.shape == (256,) and np.linalg.norm(t) == pytest.approx(1, abs=1e-6)
    cos = {name: float(t @ thumbnail(x)) for name, x in _near_copies(a, rng).items()}
    assert cos["copy"] == pytest.approx(1, abs=1e-6)
    assert cos["2 mm noise"] > 0.9999 and cos["+3 % scale"] > 0.99999 and cos["-3 % scale"] > 0.99999
    assert min(cos.values()) > 0.99, cos
    others = [float(t @ thumbnail(render(3, regime, i).depth)) for i in range(6, 30)]
    # every near-copy is closer than any other scene (outdoor views share their ground-to-horizon layout: close)
    assert max(others) < min(cos.values()) and np.median(others) < 0.95, (regime, max(others), cos)


def test_holes_nonfinite_values_and_flat_frames():
    a = render(0, "rooms", 1).depth
    a[:10, :10] = 0
    nan = a.copy()
    nan[:10, :10] = np.nan
    neg = a.copy()
    neg[:10, :10] = -1
    inf = a.copy()
    inf[:10, :10] = np.inf
    for other in (nan, neg, inf):  # every kind of hole is a hole
        np.testing.assert_array_equal(thumbnail(other), thumbnail(a))
    assert not thumbnail(np.zeros((48, 64), np.float32)).any()  # nothing valid
    assert not thumbnail(np.full((48, 64), 2.5, np.float32)).any()  # flat: no direction to describe
    one_wall = np.full((48, 64), 2.5, np.float32)
    one_wall[:, :32] = 0  # a flat wall with holes is still flat
    assert not thumbnail(one_wall).any()
    small = thumbnail(np.arange(1, 13, dtype=np.float32).reshape(3, 4), size=8)  # grows a tiny frame
    assert small.shape == (64,) and np.linalg.norm(small) == pytest.approx(1, abs=1e-6)
    batch = thumbnails([a, nan], size=4)
    assert batch.shape == (2, 16) and np.array_equal(batch[0], batch[1])
    with pytest.raises(ValueError, match="thumbnail size"):
        thumbnail(a, size=1)
    with pytest.raises(ValueError, match=r"expected an \(H, W\) depth frame"):
        thumbnail(np.zeros((2, 3, 4), np.float32))
