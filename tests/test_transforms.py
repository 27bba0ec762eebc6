"""log1p3 presets against plain per-pixel float64 implementations of their formulas."""
from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path
from typing import Iterator

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from defm_data.data.transforms import DEFM_MEAN, DEFM_STD, Log1p3Transform, load_stats, log1p3

torch.set_num_threads(1)
REALDATA = Path(__file__).resolve().parents[1].parent / "shared" / "realdata"


def paper_reference(depth: np.ndarray) -> np.ndarray:
    """Paper formulas pixel by pixel in float64: C1 min-max over valid, C2 /log1p(10), C3 /log1p(100), holes 0."""
    h, w = depth.shape
    valid_logs = [math.log1p(float(v)) for v in depth.ravel() if math.isfinite(v) and v > 0]
    lo = min(valid_logs) if valid_logs else 0.0
    hi = max(valid_logs) if valid_logs else 0.0
    out = np.zeros((3, h, w), np.float64)
    for y in range(h):
        for x in range(w):
            v = float(depth[y, x])
            if not (math.isfinite(v) and v > 0):
                continue  # hole: 0 in all channels
            lg = math.log1p(v)
            out[0, y, x] = (lg - lo) / (hi - lo) if hi > lo else 0.0
            out[1, y, x] = lg / math.log1p(10.0)
            out[2, y, x] = lg / math.log1p(100.0)
    return out


def defm_reference(depth: np.ndarray) -> np.ndarray:
    """Release formulas pixel by pixel in float64: [L/log1p(100), clip(L/log1p(9)), min-max incl. holes], normalised."""
    h, w = depth.shape
    clean = np.zeros((h, w), np.float64)
    for y in range(h):
        for x in range(w):
            v = float(depth[y, x])
            v = 0.0 if not math.isfinite(v) else v
            clean[y, x] = min(max(v, 0.0), 100.0)
    logs = [[math.log1p(clean[y, x]) for x in range(w)] for y in range(h)]
    lo = min(min(r) for r in logs)
    hi = max(max(r) for r in logs)
    out = np.zeros((3, h, w), np.float64)
    for y in range(h):
        for x in range(w):
            lg = logs[y][x]
            ch = [lg / math.log1p(100.0), min(max(lg / math.log1p(9.0), 0.0), 1.0),
                  (lg - lo) / (hi - lo) if hi > lo else 0.0]
            for c in range(3):
                out[c, y, x] = (ch[c] - DEFM_MEAN[c]) / DEFM_STD[c]
    return out


def _image(seed: int = 0, h: int = 7, w: int = 9) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.2, 150.0, (h, w)).astype(np.float32)  # spans both clip limits (9 m, 100 m)
    d[0, 0] = 0.0
    d[1, 2] = np.nan
    d[2, 3] = np.inf
    d[3, 4] = -1.0
    d[4, 5] = -np.inf
    d[5, 6] = 0.05
    return d


def test_paper_preset_matches_reference():
    d = _image()
    got = log1p3(d, "paper")
    assert got.dtype == np.float32 and got.shape == (3, 7, 9)
    np.testing.assert_allclose(got, paper_reference(d), rtol=2e-6, atol=2e-6)
    holes = ~(np.isfinite(d) & (d > 0))
    assert (got[:, holes] == 0).all()
    assert got[0][~holes].min() == pytest.approx(0.0) and got[0][~holes].max() == pytest.approx(1.0)


def test_defm_preset_matches_reference():
    for seed in range(3):
        d = _image(seed)
        got = log1p3(d, "defm")
        assert got.dtype == np.float32 and got.shape == (3, 7, 9)
        np.testing.assert_allclose(got, defm_reference(d), rtol=1e-5, atol=1e-5)


def test_defm_preset_min_max_includes_holes_and_channel_order():
    d = np.full((4, 4), 3.0, np.float32)
    d[0, 0] = 0.0  # the hole pins the min-max minimum to log1p(0) = 0
    raw = log1p3(d, "defm", normalize=False)
    assert raw[2, 1, 1] == pytest.approx(1.0)  # all valid pixels are at the max
    assert raw[0, 1, 1] == pytest.approx(math.log1p(3.0) / math.log1p(100.0), rel=1e-6)
    assert raw[1, 1, 1] == pytest.approx(math.log1p(3.0) / math.log1p(9.0), rel=1e-6)
    paper = log1p3(d, "paper", normalize=False)
    assert (paper[0] == 0).all()  # valid pixels all equal → flat → C1 = 0 (holes don't pin the min)


def test_defm_preset_follows_release_op_sequence_bitwise():
    """The released vectorised preprocessing, as a sequence of torch ops, gives identical bits."""
    from torchvision.transforms import v2 as tv

    rng = np.random.default_rng(5)
    d = torch.from_numpy(rng.uniform(0.0, 120.0, (3, 1, 20, 24)).astype(np.float32))
    d[0, 0, 0, :5] = 0.0
    d[1, 0, 3, 3] = float("nan")
    d[2] = 4.0  # flat image
    t = torch.clamp(torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 100.0)
    lg = torch.log1p(t)
    c1 = lg / math.log1p(100.0)
    c2 = torch.clamp(lg / math.log1p(9.0), 0.0, 1.0)
    mn = lg.view(3, -1).min(1)[0].view(3, 1, 1, 1)
    mx = lg.view(3, -1).max(1)[0].view(3, 1, 1, 1)
    den = mx - mn
    c3 = torch.where(den > 0, (lg - mn) / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(lg))
    want = tv.Normalize(mean=list(DEFM_MEAN), std=list(DEFM_STD))(torch.cat([c1, c2, c3], 1))
    got = log1p3(d, "defm")
    assert got.shape == (3, 3, 20, 24)
    assert torch.equal(got, want)


@pytest.mark.parametrize("preset", ["paper", "defm"])
def test_numpy_torch_batched_agree(preset):
    imgs = np.stack([_image(s) for s in range(4)])
    single = np.stack([log1p3(im, preset) for im in imgs])
    batched = log1p3(imgs, preset)
    assert batched.shape == (4, 3, 7, 9) and batched.dtype == np.float32
    np.testing.assert_array_equal(batched, single)
    t = torch.from_numpy(imgs)
    for inp in (t, t.unsqueeze(1)):
        out = log1p3(inp, preset)
        assert isinstance(out, torch.Tensor) and out.shape == (4, 3, 7, 9) and out.device == inp.device
        np.testing.assert_array_equal(out.numpy(), batched)
    out2 = log1p3(t[1], preset)
    assert out2.shape == (3, 7, 9)
    np.testing.assert_array_equal(out2.numpy(), single[1])


def test_float64_and_float16_inputs_are_cast_to_float32():
    d = _image().astype(np.float64)
    np.testing.assert_array_equal(log1p3(d, "defm"), log1p3(d.astype(np.float32), "defm"))
    assert log1p3(torch.from_numpy(d).half(), "paper").dtype == torch.float32


def test_all_hole_and_flat_images():
    z = np.zeros((5, 6), np.float32)
    assert (log1p3(z, "paper") == 0).all()
    raw = log1p3(z, "defm", normalize=False)
    assert (raw == 0).all()
    flat = np.full((5, 6), 2.5, np.float32)
    assert (log1p3(flat, "paper")[0] == 0).all() and (log1p3(flat, "defm", normalize=False)[2] == 0).all()
    one = np.zeros((5, 6), np.float32)
    one[2, 2] = 7.0
    p = log1p3(one, "paper")
    assert p[0, 2, 2] == 0.0 and p[1, 2, 2] == pytest.approx(math.log1p(7) / math.log1p(10), rel=1e-6)


def test_normalisation_options(tmp_path):
    d = _image()
    raw = log1p3(d, "paper", normalize=False)
    np.testing.assert_array_equal(log1p3(d, "paper"), raw)  # no built-in paper constants → identity
    mean, std = [0.1, 0.2, 0.3], [0.5, 0.25, 2.0]
    norm = log1p3(d, "paper", mean=mean, std=std)
    np.testing.assert_allclose(norm, (raw - np.array(mean)[:, None, None]) / np.array(std)[:, None, None], rtol=1e-6,
                               atol=1e-6)
    defm_raw = log1p3(d, "defm", normalize=False)
    np.testing.assert_allclose(log1p3(d, "defm"), (defm_raw - np.array(DEFM_MEAN)[:, None, None])
                               / np.array(DEFM_STD)[:, None, None], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="both mean and std"):
        log1p3(d, "paper", mean=mean)
    with pytest.raises(ValueError, match="unknown preset"):
        log1p3(d, "dinov2")
    with pytest.raises(TypeError, match="float metres"):
        log1p3(np.ones((4, 4), np.uint16), "paper")
    with pytest.raises(ValueError, match="shape"):
        log1p3(torch.ones(2, 3, 4, 4), "paper")


def test_load_stats_and_transform(tmp_path):
    p = tmp_path / "stats.json"
    p.write_text(json.dumps({"mean": [0.4, 0.3, 0.2], "std": [0.2, 0.1, 0.3], "count": 12}))
    mean, std = load_stats(p)
    assert mean == (0.4, 0.3, 0.2) and std == (0.2, 0.1, 0.3)
    tf = Log1p3Transform.from_stats(p, "paper")
    d = _image()
    np.testing.assert_array_equal(tf(d), log1p3(d, "paper", mean=mean, std=std))
    assert tf.to_json() == {"preset": "paper", "normalize": True, "mean": [0.4, 0.3, 0.2], "std": [0.2, 0.1, 0.3]}
    assert Log1p3Transform("defm").to_json()["mean"] == list(DEFM_MEAN)
    assert Log1p3Transform("paper").to_json()["mean"] is None
    with pytest.raises(ValueError, match="preset"):
        Log1p3Transform.from_dict({"stats": str(p)})
    tf2 = Log1p3Transform.from_dict({"preset": "paper", "stats": str(p)})
    np.testing.assert_array_equal(tf2(d), tf(d))
    import pickle

    np.testing.assert_array_equal(pickle.loads(pickle.dumps(tf))(d), tf(d))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"mean": [0.1, 0.2], "std": [1, 1, 1]}))
    with pytest.raises(ValueError, match="bad.json"):
        load_stats(bad)
    bad.write_text(json.dumps({"mean": [0.1, 0.2, 0.3], "std": [1, 0, 1]}))
    with pytest.raises(ValueError, match="std"):
        load_stats(bad)
    with pytest.raises(FileNotFoundError, match="missing.json"):
        load_stats(tmp_path / "missing.json")


def test_real_frame_defm_preset():
    import cv2

    path = REALDATA / "open3d_rgbd" / "depth" / "00000.png"
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(1000.0)
    small = d[200:216, 300:320].copy()
    small[0, :4] = 0.0
    np.testing.assert_allclose(log1p3(small, "defm"), defm_reference(small), rtol=1e-5, atol=1e-5)
    got = log1p3(small, "paper")
    ref = paper_reference(small)
    # C1 divides by a small log-span here, which magnifies float32 rounding of log1p (~1e-7) to ~1e-5.
    np.testing.assert_allclose(got[0], ref[0], atol=3e-5)
    np.testing.assert_allclose(got[1:], ref[1:], rtol=2e-6, atol=2e-6)
    full = log1p3(d, "defm", normalize=False)
    assert full.shape == (3, 480, 640) and np.isfinite(full).all()


# ------------------------------------------------------- the fast kernels against the op sequences, bit for bit

def release_op_sequence(d: torch.Tensor, normalize: bool = True) -> torch.Tensor:
    """(N,H,W) → (N,3,H,W): the release's preprocessing as plain vectorised torch ops, then Normalize."""
    from torchvision.transforms import v2 as tv

    n = d.shape[0]
    t = torch.clamp(torch.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0), 0.0, 100.0)
    lg = torch.log1p(t).unsqueeze(1)
    c1 = lg / math.log1p(100.0)
    c2 = torch.clamp(lg / math.log1p(9.0), 0.0, 1.0)
    mn = lg.reshape(n, -1).min(1)[0].view(n, 1, 1, 1)
    mx = lg.reshape(n, -1).max(1)[0].view(n, 1, 1, 1)
    den = mx - mn
    c3 = torch.where(den > 0, (lg - mn) / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(lg))
    x = torch.cat([c1, c2, c3], 1)
    return tv.Normalize(mean=list(DEFM_MEAN), std=list(DEFM_STD))(x) if normalize else x


def paper_op_sequence(d: torch.Tensor) -> torch.Tensor:
    """(N,H,W) → (N,3,H,W): the paper preset as masked vectorised torch ops (holes zeroed after the channel math)."""
    n = d.shape[0]
    valid = (torch.isfinite(d) & (d > 0)).unsqueeze(1)
    lg = torch.log1p(torch.where(valid[:, 0], d, torch.zeros_like(d))).unsqueeze(1)
    inf = torch.tensor(float("inf"))
    lo = torch.where(valid, lg, inf).reshape(n, -1).amin(1).view(n, 1, 1, 1)
    hi = torch.where(valid, lg, -inf).reshape(n, -1).amax(1).view(n, 1, 1, 1)
    ok = torch.isfinite(lo) & (hi > lo)
    c1 = torch.where(ok, (lg - torch.where(ok, lo, 0.0)) / torch.where(ok, hi - lo, 1.0), torch.zeros_like(lg))
    x = torch.cat([c1, lg / math.log1p(10.0), lg / math.log1p(100.0)], 1)
    return torch.where(valid, x, torch.zeros_like(x))


def _same_bits(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a.view(np.uint32), b.view(np.uint32))


_special = st.sampled_from([0.0, -0.0, -1.0, float("nan"), float("inf"), float("-inf"), 1e-45, 1e-38, 2.0 ** -61,
                            3.0, 100.0, 150.0, 3.4e38])


@st.composite
def depth_batches(draw) -> np.ndarray:
    n, h, w = draw(st.integers(1, 3)), draw(st.integers(1, 23)), draw(st.integers(1, 23))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    scale = draw(st.sampled_from([0.0, 1e-40, 1e-3, 1.0, 10.0, 120.0, 1e6]))
    d = (rng.random((n, h, w)) * scale).astype(np.float32)
    if draw(st.booleans()):
        d[:] = draw(_special)  # flat, all-hole or all one special value
    for _ in range(draw(st.integers(0, 12))):  # a few special values at random places
        d[draw(st.integers(0, n - 1)), draw(st.integers(0, h - 1)), draw(st.integers(0, w - 1))] = draw(_special)
    return d


#: the ways of doing the element-wise steps after log1p: the fused C module 8 elements at a time (AVX2 CPUs) and one
#: at a time (every other CPU), where it was built, and numpy's, which serves without it
STEPS = ("wide", "narrow", "numpy")


@contextlib.contextmanager
def _steps(way: str) -> Iterator[pytest.MonkeyPatch]:
    from defm_data.data import log1p3_cpu

    fused = log1p3_cpu._fused
    with pytest.MonkeyPatch.context() as mp:
        if way == "numpy":
            mp.setattr(log1p3_cpu, "_fused", None)
        elif fused is not None:
            fused.use_wide(way == "wide")  # where the CPU has no AVX2 both run one element at a time
        try:
            yield mp
        finally:
            if fused is not None:
                fused.use_wide(True)


@settings(max_examples=300, deadline=None)
@given(depth_batches(), st.sampled_from(STEPS))
@example(np.array([[[0.0, -0.0, 2.0]]], np.float32), "numpy")  # +0.0 and -0.0: which zero is the minimum reaches L - min
@example(np.array([[[2.0, -0.0, 0.0]], [[-0.0, -0.0, -0.0]]], np.float32), "numpy")
@example(np.array([[[1e-45, 3.0]], [[0.0, 2.0 ** -61]]], np.float32), "numpy")  # subnormal and tiny depths
@example(np.array([[[0.0, -0.0, 2.0] * 5]], np.float32), "wide")
@example(np.array([[[2.0, -0.0, 0.0] * 4], [[-0.0] * 12]], np.float32), "wide")
@example(np.array([[[1e-45, 3.0] * 6], [[0.0, 2.0 ** -61] * 6]], np.float32), "wide")
@example(np.array([[[0.0, -0.0, 2.0]]], np.float32), "narrow")
@example(np.array([[[2.0, -0.0, 0.0]], [[-0.0, -0.0, -0.0]]], np.float32), "narrow")
def test_fast_kernels_give_the_op_sequences_bits(d, way):
    """Holes of every kind, -0.0, subnormals, flat and all-hole images, batches: the same float32 bits, with the
    fused C steps (both loops) and with numpy's."""
    t = torch.from_numpy(d)
    with _steps(way):
        assert _same_bits(log1p3(d, "defm"), release_op_sequence(t))
        assert _same_bits(log1p3(d, "defm", normalize=False), release_op_sequence(t, normalize=False))  # signed zeros
        assert _same_bits(log1p3(t, "paper"), paper_op_sequence(t))
        assert _same_bits(log1p3(d[0], "paper", normalize=False), paper_op_sequence(t[:1])[0])
        assert _same_bits(log1p3(t[:, None], "defm"), release_op_sequence(t))


@settings(max_examples=100, deadline=None)
@given(depth_batches(), st.sampled_from([64, 128, 192]), st.sampled_from(STEPS))
def test_fast_kernels_in_small_pieces_give_the_op_sequences_bits(d, piece, way):
    """Images cut into many pieces: the min and max carried across pieces, and every piece boundary."""
    from defm_data.data import log1p3_cpu

    t = torch.from_numpy(d)
    with _steps(way) as mp:
        mp.setattr(log1p3_cpu, "PIECE", piece)
        assert _same_bits(log1p3(d, "defm"), release_op_sequence(t))
        assert _same_bits(log1p3(d, "defm", normalize=False), release_op_sequence(t, normalize=False))
        assert _same_bits(log1p3(t, "paper"), paper_op_sequence(t))
        assert _same_bits(log1p3(t, "paper", normalize=False), paper_op_sequence(t))


@pytest.mark.parametrize("preset", ["paper", "defm"])
def test_an_empty_batch_gives_an_empty_result(preset):
    assert log1p3(np.zeros((0, 4, 5), np.float32), preset).shape == (0, 3, 4, 5)
    assert log1p3(torch.zeros((0, 1, 4, 5)), preset).shape == (0, 3, 4, 5)


def test_read_only_input_is_read_without_a_warning():
    import warnings

    d = np.random.default_rng(0).random((2, 9, 11)).astype(np.float32) * 5
    ro = d.copy()
    ro.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's "not writable" warning would fail the test
        got = {p: log1p3(ro, p) for p in ("paper", "defm")}
    for p in ("paper", "defm"):
        assert _same_bits(got[p], log1p3(d, p))
    assert np.array_equal(ro, d)


def test_fast_kernels_on_a_real_frame_bitwise():
    import cv2

    path = REALDATA / "open3d_rgbd" / "depth" / "00000.png"
    if not path.exists():
        pytest.skip(f"real data not found at {path}")
    d = torch.from_numpy(cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(1000.0))
    batch = torch.stack([d, d * 7.5, torch.flip(d, (1,))])
    assert _same_bits(log1p3(batch, "defm"), release_op_sequence(batch))
    assert _same_bits(log1p3(batch, "paper"), paper_op_sequence(batch))


def test_the_fused_steps_refuse_buffers_of_other_lengths():
    from defm_data.data import log1p3_cpu

    if log1p3_cpu._fused is None:
        pytest.skip("the fused steps are not built here")
    a, b = np.zeros(8, np.float32), np.zeros(7, np.float32)
    with pytest.raises(ValueError, match="one length"):
        log1p3_cpu._fused.defm_logs(a, a.copy(), b, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0, False)
    with pytest.raises(ValueError, match="one length"):
        log1p3_cpu._fused.positive_min(np.zeros(3, np.uint8))
    with pytest.raises(TypeError):  # read-only output
        ro = np.zeros(8, np.float32)
        ro.flags.writeable = False
        log1p3_cpu._fused.min_max_channel(ro, 0.0, 1.0, False, False, 0.0, 1.0, False)
