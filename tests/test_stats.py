"""compute_stats: exact against a float64 two-pass reference, both modes, cached partials, parallel, histograms."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from _setmaker import make_set
from defm_data.sets.reader import iter_samples
from defm_data.sets import stats as stats_mod
from defm_data.sets.stats import HIST_BINS, Moments, compute_stats, processes_for, transform_fingerprint
from defm_data.data.transforms import log1p3

torch.set_num_threads(1)


def _codes(seed: int):
    def fn(i: int, h: int, w: int) -> np.ndarray:
        rng = np.random.default_rng(seed * 1000 + i)
        metres = np.exp(rng.uniform(np.log(0.005), np.log(65.0), (h, w)))  # spans below the histogram range too
        codes = np.round(metres * 1000).astype(np.uint16)
        codes[rng.random((h, w)) < 0.15] = 0  # holes
        if i % 5 == 0:
            codes[:] = 0  # an all-hole frame
        return codes
    return fn


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("statsets")
    make_set(d / "near", "near", [9, 4, 6], h=12, w=16, codes_fn=_codes(1))
    make_set(d / "far", "far", [10, 10], h=8, w=10, codes_fn=_codes(2))
    return d


def _mixture(d: Path) -> dict:
    return {"seed": 0, "epoch_samples": 100, "sources": [{"name": "near", "path": str(d / "near"), "weight": 3.0},
                                                         {"name": "far", "path": str(d / "far"), "weight": 1.0}]}


def _pixels(set_dir: Path, preset: str) -> np.ndarray:
    return np.concatenate([log1p3(s["depth"], preset, normalize=False).reshape(3, -1).astype(np.float64)
                           for s in iter_samples(set_dir)], axis=1)


@pytest.mark.parametrize("preset", ["paper", "defm"])
def test_both_modes_match_float64_two_pass(two_sets, tmp_path, preset):
    res = compute_stats(_mixture(two_sets), tmp_path / "stats.json", preset=preset, progress=False, plot=False)
    near, far = _pixels(two_sets / "near", preset), _pixels(two_sets / "far", preset)
    allx = np.concatenate([near, far], axis=1)
    mean = allx.mean(axis=1)
    std = np.sqrt(((allx - mean[:, None]) ** 2).mean(axis=1))
    assert np.allclose(res["mean"], mean, rtol=1e-10, atol=1e-12)
    assert np.allclose(res["std"], std, rtol=1e-10, atol=1e-12)
    assert res["num_pixels"] == allx.shape[1] == 19 * 192 + 20 * 80 and res["num_samples"] == 39
    # weighted: quotas 75 / 25 of 100 samples; each source's pixels share its weight equally
    w = np.concatenate([np.full(near.shape[1], 0.75 / near.shape[1]), np.full(far.shape[1], 0.25 / far.shape[1])])
    wmean = (allx * w).sum(axis=1)
    wstd = np.sqrt((((allx - wmean[:, None]) ** 2) * w).sum(axis=1))
    wres = res["modes"]["weighted"]
    assert np.allclose(wres["mean"], wmean, rtol=1e-10) and np.allclose(wres["std"], wstd, rtol=1e-10)
    assert wres["weights"] == {"near": 0.75, "far": 0.25}
    assert not np.allclose(wmean, mean)  # the two modes really differ here
    for name, x in (("near", near), ("far", far)):
        ps = res["per_source"][name]
        assert np.allclose(ps["mean"], x.mean(axis=1), rtol=1e-10) and ps["num_pixels"] == x.shape[1]
    res_w = compute_stats(_mixture(two_sets), tmp_path / "w.json", preset=preset, mode="weighted", progress=False,
                          plot=False)
    assert res_w["mean"] == wres["mean"] and res_w["mode"] == "weighted"


def test_histograms_and_valid_fraction(two_sets, tmp_path):
    res = compute_stats(two_sets / "near", tmp_path / "s.json", progress=False, plot=False)
    depths = [s["depth"] for s in iter_samples(two_sets / "near")]
    allv = np.concatenate([d[d > 0] for d in depths])
    h = res["histograms"]["near"]
    assert len(h["counts"]) == HIST_BINS and len(h["edges_m"]) == HIST_BINS + 1
    ref, _ = np.histogram(allv, bins=np.asarray(h["edges_m"]))
    assert h["counts"] == ref.tolist()  # (no value sits exactly on the top edge, numpy's only closed bin)
    assert sum(h["counts"]) + h["below"] + h["above"] == allv.size
    assert h["below"] == int((allv.astype(np.float64) < h["edges_m"][0]).sum()) > 0
    assert h["invalid"] == sum(int((d == 0).sum()) for d in depths)
    vf = res["valid_fraction"]["near"]
    assert sum(vf["counts"]) == 19 and vf["counts"][0] >= 4  # the all-hole frames
    assert np.isclose(vf["mean"], np.mean([(d > 0).mean() for d in depths]))
    assert res["modes"]["pixels"] == {"mean": res["mean"], "std": res["std"]}


def test_partials_cached_reused_and_parallel(two_sets, tmp_path):
    m = _mixture(two_sets)
    r1 = compute_stats(m, tmp_path / "a.json", progress=False, plot=False, resume=False)
    assert r1["shards"] == {"total": 5, "computed": 5, "reused": 0}
    parts = sorted((two_sets / "near" / ".stats" / "paper").glob("*.json"))
    assert [p.name for p in parts] == ["near-0000-0000.json", "near-0001-0000.json", "near-0002-0000.json"]
    rec = json.loads(parts[0].read_text())
    assert rec["key"]["transform"] == transform_fingerprint("paper") != transform_fingerprint("defm")
    r2 = compute_stats(m, tmp_path / "b.json", progress=False, plot=False)
    assert r2["shards"]["reused"] == 5 and r2["mean"] == r1["mean"] and r2["std"] == r1["std"]
    parts[1].unlink()  # an interrupted run: one shard missing
    (two_sets / "far" / ".stats" / "paper" / "far-0000-0000.json").write_text("{broken")
    r3 = compute_stats(m, tmp_path / "c.json", progress=False, plot=False, workers=2)
    assert r3["shards"] == {"total": 5, "computed": 2, "reused": 3}
    assert np.allclose(r3["mean"], r1["mean"], rtol=1e-13) and np.allclose(r3["std"], r1["std"], rtol=1e-13)
    on_disk = json.loads((tmp_path / "c.json").read_text())
    assert on_disk["mean"] == r3["mean"] and on_disk["preset"] == "paper" and on_disk["mode"] == "pixels"


def test_plot_and_corrupt_shard_counted(tmp_path):
    d = make_set(tmp_path / "c", "c", [5, 5], codes_fn=_codes(3))
    shard = d / "c-0001-0000.tar"
    shard.write_bytes(shard.read_bytes()[:3000])  # truncated
    res = compute_stats(d, tmp_path / "out" / "stats.json", progress=False)
    png = Path(res["plot"])
    assert png == tmp_path / "out" / "stats.png" and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert res["errors"].get("truncated_shard") == 1 and 5 <= res["num_samples"] < 10


def test_moments_merge_is_exact_and_stable():
    rng = np.random.default_rng(0)
    x = 1e4 + rng.standard_normal((3, 100_000))  # large offset: naive Σx² would lose digits
    parts = np.array_split(x, 7, axis=1)
    m = Moments.empty()
    for p in parts:
        m = m.merge(Moments.of(p))
    assert np.allclose(m.mean, x.mean(axis=1), rtol=1e-15)
    assert np.allclose(m.std, x.std(axis=1), rtol=1e-9)


def _metres(seed: int):
    def fn(i: int, h: int, w: int) -> np.ndarray:
        rng = np.random.default_rng(seed * 1000 + i)
        d = np.exp(rng.uniform(np.log(0.02), np.log(300.0), (h, w))).astype(np.float32)  # beyond both clip limits
        d[rng.random((h, w)) < 0.1] = 0.0
        return d
    return fn


def _two_pass(xs: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    allx = np.concatenate(xs, axis=1)
    mean = allx.mean(axis=1)
    return mean, np.sqrt(((allx - mean[:, None]) ** 2).mean(axis=1))


@pytest.mark.parametrize("preset", ["paper", "defm"])
def test_every_stored_dtype_and_mixed_divisors_match_float64_two_pass(tmp_path, preset):
    """uint16 codes with a divisor per frame, float16 (counted per bit pattern, holes and all) and float32 (the
    per-pixel path) give the moments and histograms of a float64 two-pass over every transformed pixel."""
    make_set(tmp_path / "codes", "codes", [7, 5], h=9, w=11, codes_fn=_codes(4),
             divisor_fn=lambda i: (1000.0, 5000.0, 256.0, 6553.5)[i % 4])
    make_set(tmp_path / "f16", "f16", [6, 6], h=10, w=7, metres_fn=_metres(5))
    make_set(tmp_path / "f32", "f32", [4], h=5, w=13, metres_fn=_metres(6), float_storage="f32")
    mix = {"seed": 0, "epoch_samples": 40, "sources": [{"name": n, "path": str(tmp_path / n), "weight": 1.0}
                                                       for n in ("codes", "f16", "f32")]}
    res = compute_stats(mix, tmp_path / "s.json", preset=preset, progress=False, plot=False)
    xs = {n: [log1p3(s["depth"], preset, normalize=False).reshape(3, -1).astype(np.float64)
              for s in iter_samples(tmp_path / n)] for n in ("codes", "f16", "f32")}
    mean, std = _two_pass([x for v in xs.values() for x in v])
    assert np.allclose(res["mean"], mean, rtol=1e-10, atol=1e-12) and np.allclose(res["std"], std, rtol=1e-10)
    for n, x in xs.items():
        m, sd = _two_pass(x)
        ps = res["per_source"][n]
        assert np.allclose(ps["mean"], m, rtol=1e-10, atol=1e-12) and np.allclose(ps["std"], sd, rtol=1e-10)
        depths = [s["depth"] for s in iter_samples(tmp_path / n)]
        valid = np.concatenate([d[d > 0] for d in depths])
        h = res["histograms"][n]
        assert h["counts"] == np.histogram(valid, bins=np.asarray(h["edges_m"]))[0].tolist()
        assert h["invalid"] == sum(int((d <= 0).sum()) for d in depths)
        assert sum(h["counts"]) + h["below"] + h["above"] == valid.size
        vf = res["valid_fraction"][n]
        assert np.isclose(vf["mean"], np.mean([(d > 0).mean() for d in depths]), rtol=1e-12)


def test_workers_give_the_same_bytes_and_small_jobs_stay_in_one_process(two_sets, tmp_path, monkeypatch):
    assert processes_for(8, frames=39, tasks=5) == 1  # too little work for a second process
    assert processes_for(2, frames=10_000, tasks=1) == 1 and processes_for(1, frames=10_000, tasks=9) == 1
    serial = compute_stats(_mixture(two_sets), tmp_path / "a.json", progress=False, plot=False, resume=False)
    monkeypatch.setattr(stats_mod, "MIN_FRAMES_PER_PROCESS", 1)
    monkeypatch.setattr(stats_mod, "usable_cpus", lambda: 4)
    used = []
    run_pass = stats_mod.run_pass
    monkeypatch.setattr(stats_mod, "run_pass", lambda *a, **kw: used.append(kw["opts"].workers) or run_pass(*a, **kw))
    parallel = compute_stats(_mixture(two_sets), tmp_path / "b.json", progress=False, plot=False, resume=False,
                             workers=3)
    assert parallel["shards"]["computed"] == 5 and used == [3]
    for k in ("mean", "std", "modes", "per_source", "histograms", "valid_fraction", "errors"):
        assert parallel[k] == serial[k]


def test_a_sample_the_reader_refuses_is_counted_not_used(tmp_path):
    """The stats path reads stored codes through the reader's decode, so a record it refuses (here a divisor of 0)
    is a counted corrupt sample, and the moments are those of the other samples."""
    import json as _json

    from defm_data.format.record import encode_sample
    from defm_data.format.sample import DepthSample

    codes = _codes(7)
    _, bad_rec = encode_sample(DepthSample(origin={"path": "000003"}, codes=codes(3, 12, 16), divisor=1000.0),
                                         source="c", key="c_000003", level=1)
    bad_rec["storage"]["divisor"] = 0
    d = make_set(tmp_path / "c", "c", [6], h=12, w=16, codes_fn=codes,
                 extra_members={3: {"json": _json.dumps(bad_rec).encode()}})
    res = compute_stats(d, tmp_path / "s.json", progress=False, plot=False)
    assert res["errors"] == {"corrupt_sample": 1} and res["num_samples"] == 5
    mean, std = _two_pass([log1p3(s["depth"], "paper", normalize=False).reshape(3, -1).astype(np.float64)
                           for s in iter_samples(d)])
    assert np.allclose(res["mean"], mean, rtol=1e-10) and np.allclose(res["std"], std, rtol=1e-10)
