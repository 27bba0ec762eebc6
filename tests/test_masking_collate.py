"""iBOT masking generator and the multi-crop collate function."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from defm_data.data.collate import CropCollator, collate_crops
from defm_data.data.masking import MaskingGenerator
from defm_data.data.multicrop import DepthMultiCrop

torch.set_num_threads(1)
REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def _bbox(mask: np.ndarray) -> tuple[int, int]:
    ys, xs = np.nonzero(mask)
    return int(ys.max() - ys.min() + 1), int(xs.max() - xs.min() + 1)


def test_masking_defaults_and_count_bounds():
    mg = MaskingGenerator((16, 16))
    assert mg.max_num_patches == 128 and mg.min_num_patches == 4
    assert mg.log_aspect[0] == pytest.approx(np.log(0.3)) and mg.log_aspect[1] == pytest.approx(np.log(1 / 0.3))
    rng = np.random.default_rng(0)
    for target in (0, 4, 25, 60, 128, 200):
        for _ in range(20):
            m = mg(target, rng)
            assert m.shape == (16, 16) and m.dtype == bool
            assert m.sum() <= target  # never exceeds the target
    fills = [mg(100, rng).sum() for _ in range(50)]
    assert np.mean(fills) > 90  # the block loop gets close to the target on average


def test_each_block_is_a_rectangle_with_bounded_aspect():
    mg = MaskingGenerator((16, 16), min_num_patches=16, max_num_patches=16)
    rng = np.random.default_rng(1)
    placed = 0
    for _ in range(50):
        m = np.zeros((16, 16), bool)
        n = mg._place_block(m, 16, rng)
        assert n == m.sum() <= 16
        if n == 0:
            continue
        placed += 1
        h, w = _bbox(m)
        assert m.sum() == h * w and h < 16 and w < 16  # one solid block, never a full row/column
        # area 16 at an aspect in [0.3, 3.33], rounded: 2x8 .. 8x2 at the extremes, never a 1-wide strip
        assert min(h, w) >= 2 and 0.2 <= h / w <= 5
    assert placed > 40


def test_masking_deterministic_and_needs_generator():
    mg = MaskingGenerator((14, 10), max_num_patches=40)
    a = mg(50, np.random.default_rng(3))
    b = mg(50, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (14, 10)
    with pytest.raises(TypeError, match="Generator"):
        mg(10)
    with pytest.raises(ValueError, match="aspect"):
        MaskingGenerator(min_aspect=2.0, max_aspect=1.0)


def _samples(b: int, n_global: int = 2, n_local: int = 3, g: int = 28, loc: int = 14) -> list[dict]:
    """Crops whose values encode (image, kind, crop index) so the stacking order can be read back."""
    out = []
    for i in range(b):
        crops = {
            "global": [torch.full((3, g, g), float(100 * i + c)) for c in range(n_global)],
            "local": [torch.full((3, loc, loc), float(-(100 * i + c) - 1)) for c in range(n_local)],
        }
        out.append({"crops": crops, "label": i if i % 2 else -1, "source": f"src{i % 2}", "key": f"k{i:03d}"})
    return out


def test_collate_shapes_and_crop_major_order():
    b = 5
    mg = MaskingGenerator((2, 2), min_num_patches=1, max_num_patches=2)
    out = collate_crops(_samples(b), mask_generator=mg, rng=np.random.default_rng(0))
    gc, lc = out["global_crops"], out["local_crops"]
    assert gc.shape == (2 * b, 3, 28, 28) and gc.dtype == torch.float32
    assert lc.shape == (3 * b, 3, 14, 14) and lc.dtype == torch.float32
    # crop-major: row r holds image r % B's crop r // B
    assert [int(gc[r, 0, 0, 0]) for r in range(2 * b)] == [100 * (r % b) + r // b for r in range(2 * b)]
    assert [int(lc[r, 0, 0, 0]) for r in range(3 * b)] == [-(100 * (r % b) + r // b) - 1 for r in range(3 * b)]
    assert out["labels"].dtype == torch.int64 and out["labels"].tolist() == [-1, 1, -1, 3, -1]
    assert out["sources"] == ["src0", "src1", "src0", "src1", "src0"]
    assert out["keys"] == [f"k{i:03d}" for i in range(b)]
    assert out["n_global"] == 2 and out["n_local"] == 3
    assert out["masks"].shape == (2 * b, 4) and out["masks"].dtype == torch.bool


def test_collate_mask_counts_ratios_and_weights():
    b, n_global = 8, 2
    mg = MaskingGenerator((16, 16))
    samples = _samples(b, n_global=n_global, n_local=0, g=224)
    for p in (0.5, 0.25, 1.0, 0.0):
        out = collate_crops(samples, mask_generator=mg, mask_probability=p, mask_ratio=(0.1, 0.5),
                            rng=np.random.default_rng(1))
        masks = out["masks"]
        n_img = n_global * b
        counts = masks.sum(1)
        n_expected = int(n_img * p)
        assert int((counts > 0).sum()) == n_expected
        ratios = np.linspace(0.1, 0.5, n_expected + 1)
        assert out["upperbound"] == sum(int(256 * r) for r in ratios[1:])
        assert int(counts.max()) <= int(256 * 0.5)
        if n_expected:
            assert int(counts[counts > 0].min()) >= 4
            # stratified: the k-th smallest count never exceeds the k-th stratum's upper end
            srt = np.sort(counts[counts > 0].numpy())
            assert (srt <= np.floor(256 * ratios[1:])).all()
        # indices and weights
        flat = masks.flatten()
        assert out["mask_indices"].dtype == torch.int64
        assert torch.equal(out["mask_indices"], torch.nonzero(flat).flatten())
        assert out["n_masked_patches"] == int(flat.sum()) == out["mask_indices"].numel()
        w = out["masks_weight"]
        assert w.dtype == torch.float32 and w.numel() == out["n_masked_patches"]
        assert float(w.sum()) == pytest.approx(float((counts > 0).sum()), rel=1e-5)
        img_of = out["mask_indices"] // 256
        np.testing.assert_allclose(w.numpy(), 1.0 / counts[img_of].numpy(), rtol=1e-6)
        assert out["local_crops"].shape == (0, 3, 98, 98)


def test_collate_masks_are_shuffled_and_deterministic():
    mg = MaskingGenerator((16, 16))
    samples = _samples(16, g=224, n_local=1)
    a = collate_crops(samples, mask_generator=mg, rng=np.random.default_rng(7))
    b = collate_crops(samples, mask_generator=mg, rng=np.random.default_rng(7))
    for k in ("masks", "mask_indices", "masks_weight", "global_crops", "local_crops"):
        assert torch.equal(a[k], b[k])
    assert a["upperbound"] == b["upperbound"]
    masked_rows = torch.nonzero(a["masks"].any(1)).flatten().tolist()
    assert masked_rows != list(range(16))  # not simply the first half
    c = collate_crops(samples, mask_generator=mg, rng=np.random.default_rng(8))
    assert not torch.equal(a["masks"], c["masks"])


def test_collate_errors():
    mg = MaskingGenerator((16, 16))
    s = _samples(2, g=28)
    with pytest.raises(ValueError, match="mask generator grid"):
        collate_crops(s, mask_generator=mg, rng=np.random.default_rng(0))
    s2 = _samples(2, g=224)
    s2[1]["crops"]["local"].pop()
    with pytest.raises(ValueError, match="sample 1"):
        collate_crops(s2, mask_generator=mg, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="multiple of patch_size"):
        collate_crops(_samples(2, g=30), mask_generator=mg, rng=np.random.default_rng(0))
    with pytest.raises(TypeError, match="Generator"):
        collate_crops(_samples(2, g=224), mask_generator=mg, rng=None)


def test_end_to_end_real_frame_through_dataloader():
    path = REALDATA / "open3d_rgbd" / "depth" / "00000.png"
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    import cv2

    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(1000.0)
    mc = DepthMultiCrop(global_size=112, local_size=56, n_global=2, n_local=2)
    samples = [{"crops": mc(d, np.random.default_rng(i)), "label": -1, "source": "redwood", "key": f"f{i}"}
               for i in range(3)]
    coll = CropCollator(patch_size=14, global_size=112, local_size=56, seed=0)
    loader = torch.utils.data.DataLoader(samples, batch_size=3, collate_fn=coll, num_workers=0)
    batch = next(iter(loader))
    assert batch["global_crops"].shape == (6, 3, 112, 112) and batch["local_crops"].shape == (6, 3, 56, 56)
    assert batch["masks"].shape == (6, 64) and int(batch["masks"].any(1).sum()) == 3
    assert torch.isfinite(batch["global_crops"]).all()
