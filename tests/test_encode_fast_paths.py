"""The shortcuts of encoding (uint16 codes kept as they are, summaries from value histograms) give exactly the
record, payload and metres of the direct computation: depth_summary over every decoded pixel."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from defm_data.format.record import encode_sample_with_depth
from defm_data.format.sample import DepthSample, codes_to_metres, count_values, depth_summary, from_raw


@st.composite
def code_frames(draw) -> tuple[np.ndarray, float, float, float]:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    h, w = draw(st.integers(1, 40)), draw(st.integers(1, 40))
    top = draw(st.sampled_from([2, 300, 3000, 65536]))
    codes = rng.integers(0, top, (h, w)).astype(np.uint16)
    codes[rng.random((h, w)) < draw(st.floats(0, 1))] = 0
    divisor = draw(st.sampled_from([1000.0, 5000.0, 256.0, 6553.5, 512.0, 1.0, 0.25, 1e30]))
    return codes, divisor, draw(st.sampled_from([1000.0, 20.0, 1.5, 1e-3])), draw(st.sampled_from([0.0, 0.0, 0.3]))


@settings(max_examples=400, deadline=None)
@given(code_frames(), st.booleans())
def test_codes_record_equals_the_direct_summary(frame, as_int32):
    codes, divisor, max_depth, min_depth = frame
    given_codes = codes.astype(np.int32) if as_int32 else codes  # the general path and the uint16 one
    s = DepthSample(origin={"path": "x"}, codes=given_codes, divisor=divisor, max_depth=max_depth, min_depth=min_depth)
    members, rec, metres = encode_sample_with_depth(s, source="t", key="k", level=1)
    m = codes_to_metres(codes, divisor)
    kept = np.where((m > max_depth) | (m < min_depth), 0, codes).astype(np.uint16)  # out-of-range codes become 0
    want = codes_to_metres(kept, divisor)
    assert np.array_equal(metres, want)
    assert {k: rec[k] for k in ("valid_fraction", "depth_min", "depth_median", "depth_max")} == depth_summary(want)
    _, rec2, none = encode_sample_with_depth(s, source="t", key="k", level=1, with_metres=False)
    assert none is None and rec2 == rec
    assert given_codes.dtype == (np.int32 if as_int32 else np.uint16)  # the caller's array is left alone


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["f16", "f32"]), st.sampled_from([1000.0, 70000.0, 4.0]))
def test_float_record_equals_the_direct_summary(seed, storage, max_depth):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 30)), int(rng.integers(1, 30))
    d = np.exp(rng.uniform(-12, 12, (h, w))).astype(np.float32)
    for value, frac in ((np.nan, 0.1), (0.0, 0.1), (-2.0, 0.05), (np.inf, 0.02)):
        d[rng.random((h, w)) < frac] = value
    if rng.random() < 0.2:
        d[:] = 0.0
    with np.errstate(over="ignore"):
        _, rec, metres = encode_sample_with_depth(DepthSample(origin={"path": "x"}, depth=d, max_depth=max_depth),
                                                  source="t", key="k", level=1, float_storage=storage)
    assert {k: rec[k] for k in ("valid_fraction", "depth_min", "depth_median", "depth_max")} == depth_summary(metres)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([np.uint8, np.uint16]), st.lists(st.integers(-5, 70000), max_size=3))
def test_from_raw_unsigned_equals_the_general_integer_path(seed, dtype, invalid):
    rng = np.random.default_rng(seed)
    raw = rng.integers(0, np.iinfo(dtype).max + 1, (7, 9)).astype(dtype)
    invalid = invalid + [int(raw[0, 0])]
    before = raw.copy()
    fast = from_raw(raw, origin={"path": "x"}, divisor=1000.0, invalid=invalid)
    general = from_raw(raw.astype(np.int32), origin={"path": "x"}, divisor=1000.0, invalid=invalid)
    assert fast.codes.dtype == general.codes.dtype == np.uint16 and np.array_equal(fast.codes, general.codes)
    assert np.array_equal(raw, before)


@pytest.fixture(params=["c", "opencv"])
def counting(request, monkeypatch):
    """Both ways of counting 16-bit values: the C count (when built) and OpenCV's, which serves without it."""
    from defm_data.format import sample

    if request.param == "c" and sample._count_u16 is None:
        pytest.skip("the C count is not built here")
    if request.param == "opencv":
        monkeypatch.setattr(sample, "_count_u16", None)
    return request.param


def test_the_c_count_counts_the_range_and_what_lies_outside():
    from defm_data.format import sample

    if sample._count_u16 is None:
        pytest.skip("the C count is not built here")
    rng = np.random.default_rng(5)
    for n in (0, 1, 3, 4, 5, 1001):
        px = rng.integers(0, 65536, n).astype(np.uint16)
        px[: n // 3] = 65535
        for lo, hi in ((0, 65535), (100, 40000), (65535, 65535), (0, 0), (7, 9)):
            values, counts = np.full(hi - lo + 1, 7, np.uint16), np.full(hi - lo + 1, 99, np.int64)
            distinct, outside = sample._count_u16(px, lo, hi, values, counts)
            inside = px[(px >= lo) & (px <= hi)]
            want_v, want_c = np.unique(inside, return_counts=True)
            assert np.array_equal(values[:distinct], want_v) and np.array_equal(counts[:distinct], want_c), (n, lo, hi)
            assert outside == n - len(inside)
    px = np.arange(10, dtype=np.uint16)

    def bufs(k):
        return np.empty(k, np.uint16), np.empty(k, np.int64)

    for lo, hi, (v, c) in ((5, 4, bufs(0)), (-1, 3, bufs(5)), (0, 65536, bufs(65537)), (0, 3, bufs(3)),
                           (0, 3, (np.empty(4, np.uint16), np.empty(4, np.int32)))):
        with pytest.raises(ValueError):
            sample._count_u16(px, lo, hi, v, c)
    with pytest.raises((BufferError, ValueError)):
        sample._count_u16(np.arange(20, dtype=np.uint16)[::2], 0, 19, *bufs(20))  # not contiguous
    with pytest.raises(TypeError):
        sample._count_u16(px, 0, 9, bufs(10)[0].tobytes(), bufs(10)[1])  # read-only output


def test_count_values_of_every_countable_dtype(monkeypatch, counting):
    from defm_data.format import sample

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 65536, (37, 41)).astype(np.uint16), rng.integers(0, 256, (5, 300)).astype(np.uint8),
              rng.standard_normal((20, 30)).astype(np.float16), np.full((3, 4), 7, np.uint16)]
    frames[2][0, :4] = [np.nan, np.inf, -0.0, 0.0]
    for f in frames:
        for cv2_limit in (sample._CV2_MAX_PIXELS, 7):  # in one piece, and in pieces as huge frames are
            monkeypatch.setattr(sample, "_CV2_MAX_PIXELS", cv2_limit)
            values, counts = count_values(f)
            want_v, want_c = np.unique(f.view(np.uint16 if f.itemsize == 2 else np.uint8), return_counts=True)
            assert values.dtype == f.dtype and np.array_equal(values.view(want_v.dtype), want_v)
            assert np.array_equal(counts, want_c)
    assert count_values(np.zeros((2, 2), np.float32)) is None


def test_count_values_checks_its_range_guess(counting):
    rng = np.random.default_rng(1)
    f = rng.integers(300, 4000, (30, 40)).astype(np.uint16)
    f[0, :5] = 0
    want = count_values(f)
    for guess in ((0, 3999), (0, 65535), (300, 3999), (1, 2), (5000, 6000), (0, 0), (7, 3)):  # right, wide, wrong
        got = count_values(f, guess)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1]), guess


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 260), st.integers(1, 700), st.sampled_from([np.uint16, np.uint8]),
       st.sampled_from([1 << 20, 5000]), st.sampled_from([None, 30000]), st.booleans())
def test_count_values_in_bands_counts_every_pixel_once(seed, h, w, dtype, band_elements, pieces, opencv):
    """Counting visits the frame in groups of four (C) or across bands, a reordered block at a time, with the rest
    in row order (OpenCV): every pixel still counts once, whatever the shape, however many blocks and pieces (runs
    of a value, as in depth)."""
    from defm_data.format import sample

    rng = np.random.default_rng(seed)
    runs = rng.integers(1, 12, h * w)
    f = np.repeat(rng.integers(0, np.iinfo(dtype).max + 1, h * w), runs)[:h * w].astype(dtype).reshape(h, w)
    with pytest.MonkeyPatch.context() as mp:
        if opencv:
            mp.setattr(sample, "_count_u16", None)
        mp.setattr(sample, "_BAND_ELEMENTS", band_elements)
        if pieces:
            mp.setattr(sample, "_CV2_MAX_PIXELS", pieces)
        values, counts = count_values(f)
    want_v, want_c = np.unique(f, return_counts=True)
    assert np.array_equal(values, want_v) and np.array_equal(counts, want_c)
