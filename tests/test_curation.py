"""Curation: every decision is counted by reason in the manifest; per-source defaults; ``--dry-run`` writes nothing."""
from __future__ import annotations

import hashlib

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

import defm_data
from defm_data.cli import app
from defm_data.convert.curation import REASONS, CurationOptions, Curator, sequence_offsets
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.format.keys import make_key
from defm_data.format.manifest import load_manifest

H, W = 48, 64


def frame(seed: int, lo: float = 1.0, hi: float = 5.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    a, b = rng.uniform(1, 3, 2)
    return (lo + (hi - lo) * (0.5 + 0.25 * np.sin(a * x / W * 6) + 0.25 * np.cos(b * y / H * 4))).astype(np.float32)


def quality_tree(root):
    """Frames built so that each filter fires exactly once; expected decision per file."""
    good0 = frame(0)
    sparse = frame(2)
    sparse[: int(H * 0.8)] = 0.0
    far = frame(4, 70.0, 90.0)
    files = {
        "a/000.npy": (good0, None),
        "a/001.npy": (good0.copy(), "near_duplicate"),      # same as the last kept frame of sequence a
        "a/002.npy": (sparse, "low_valid_fraction"),        # 20 % valid
        "a/003.npy": (np.full((H, W), 2.0, np.float32), "near_constant"),
        "a/004.npy": (far, "depth_out_of_range"),           # median ~80 m
        "a/005.npy": (frame(5), None),
        "b/000.npy": (good0.copy(), None),                  # same pixels, other sequence: not a duplicate
        "b/001.npy": (frame(6), None),
    }
    for rel, (d, _) in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        np.save(root / rel, d)
    (root / "b" / "002.npy").write_bytes(b"\x93NUMPY broken")  # an unreadable input: a skip, not a curation drop
    return {rel: why for rel, (_, why) in files.items()}


QUALITY = {"min_valid_fraction": 0.5, "max_median_depth": 50.0, "min_depth_spread": 0.05, "dedup_threshold": 0.01}
QUALITY_FLAGS = ["--min-valid-fraction", "0.5", "--max-median-depth", "50", "--min-depth-spread", "0.05",
                 "--dedup-threshold", "0.01"]


def expected_counts(decisions: dict[str, str | None]) -> dict:
    dropped: dict[str, int] = {}
    for why in decisions.values():
        if why:
            dropped[why] = dropped.get(why, 0) + 1
    return {"kept": sum(1 for w in decisions.values() if w is None), "dropped": dropped}


def test_every_quality_decision_is_counted_in_the_manifest(tmp_path):
    decisions = quality_tree(tmp_path / "in")
    convert(ConvertSpec(source="folder", root=str(tmp_path / "in"), out=str(tmp_path / "out"), curation=QUALITY),
            progress=False)
    man = load_manifest(tmp_path / "out")
    assert man["curation"] == expected_counts(decisions)
    assert set(man["curation"]["dropped"]) <= set(REASONS)
    assert man["curation_options"]["dedup_threshold"] == 0.01 and man["curation_options"]["min_valid_fraction"] == 0.5
    assert {k: v["count"] for k, v in man["skipped"].items()} == {"unreadable": 1}
    kept = sorted(s["meta"]["origin"]["path"] for s in defm_data.iter_samples(tmp_path / "out"))
    assert kept == sorted(rel for rel, why in decisions.items() if why is None)
    assert man["num_samples"] == len(kept)


def blake01(key: str, seed: int) -> float:
    # the documented rule: blake2b-64 of "<seed>:<key>", little-endian, as a fraction of 2^64
    return int.from_bytes(hashlib.blake2b(f"{seed}:{key}".encode(), digest_size=8).digest(), "little") / 2 ** 64


def test_stride_and_keep_fraction_are_counted_and_order_free(tmp_path):
    root = tmp_path / "in"
    items = [f"{seq}/{i:03d}.npy" for seq in ("s1", "s2") for i in range(15)]
    for n, rel in enumerate(items):
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        np.save(root / rel, frame(100 + n))
    cur = {"stride": 3, "keep_fraction": 0.5, "seed": 7}
    convert(ConvertSpec(source="folder", root=str(root), out=str(tmp_path / "out"), curation=cur), progress=False)
    after_stride = [rel for rel in items if int(rel[-7:-4]) % 3 == 0]
    expect_kept = sorted(rel for rel in after_stride if blake01(make_key("folder", {"path": rel}), 7) < 0.5)
    assert 0 < len(expect_kept) < len(after_stride)
    man = load_manifest(tmp_path / "out")
    assert man["curation"] == {"kept": len(expect_kept),
                               "dropped": {"stride": 20, "subsample": len(after_stride) - len(expect_kept)}}
    assert sorted(s["meta"]["origin"]["path"] for s in defm_data.iter_samples(tmp_path / "out")) == expect_kept


def test_stride_with_sequence_offsets_does_not_depend_on_unit_boundaries():
    items = [f"s/{i:03d}" for i in range(10)]
    units = [items[0:4], items[4:8], items[8:10]]
    offsets = sequence_offsets(units, lambda it: it.split("/")[0])
    assert offsets == [{"s": 0}, {"s": 4}, {"s": 8}]
    kept = []
    d = frame(1)
    for unit, off in zip(units, offsets):
        c = Curator(CurationOptions(stride=3), seq_offsets=off)
        kept += [it for it in unit if c.decide(it, "s", d, {"valid_fraction": 1.0, "depth_median": 3.0}) is None]
    assert kept == ["s/000", "s/003", "s/006", "s/009"]


def test_empty_frame_with_spread_filter_is_dropped_not_a_crash():
    c = Curator(CurationOptions(min_valid_fraction=0.0, min_depth_spread=0.1))
    assert c.decide("k", "s", np.zeros((8, 8), np.float32),
                    {"valid_fraction": 0.0, "depth_median": 0.0}) == "near_constant"


def test_dry_run_reports_what_a_real_run_keeps_and_writes_nothing(tmp_path):
    decisions = quality_tree(tmp_path / "in")
    want = expected_counts(decisions)
    out = tmp_path / "out"
    runner = CliRunner()
    res = runner.invoke(app, ["convert", "folder", str(tmp_path / "in"), "--out", str(out), "--dry-run",
                              "--no-progress", *QUALITY_FLAGS])
    assert res.exit_code == 0, res.output
    assert f"(nothing written): {want['kept']} samples would be kept" in res.output
    for reason, n in want["dropped"].items():
        assert f"curation would drop {reason}: {n}" in res.output
    assert not out.exists()
    res = runner.invoke(app, ["convert", "folder", str(tmp_path / "in"), "--out", str(out), "--no-progress",
                              *QUALITY_FLAGS])
    assert res.exit_code == 0, res.output
    assert load_manifest(out)["curation"] == want


def test_per_source_defaults_apply_and_flags_override(tmp_path):
    # Replica's default removes repeats of a camera that did not move; --dedup-threshold 0 turns it off
    res_dir = tmp_path / "Replica" / "room0" / "results"
    res_dir.mkdir(parents=True)
    y, x = np.mgrid[0:680, 0:1200]
    base = (6553.5 * (1.0 + x / 1200 + y / 680)).astype(np.uint16)
    moved = (6553.5 * (1.5 + 2 * x / 1200 + 0.5 * y / 680)).astype(np.uint16)
    for i, img in enumerate([base, base, moved]):
        cv2.imwrite(str(res_dir / f"depth{i:06d}.png"), img)
    runner = CliRunner()
    res = runner.invoke(app, ["convert", "replica", str(tmp_path / "Replica"), "--out", str(tmp_path / "o1"),
                              "--no-progress", "--zstd-level", "1"])
    assert res.exit_code == 0, res.output
    man = load_manifest(tmp_path / "o1")
    assert man["curation_options"]["dedup_threshold"] == pytest.approx(0.002)
    assert man["curation"] == {"kept": 2, "dropped": {"near_duplicate": 1}}
    res = runner.invoke(app, ["convert", "replica", str(tmp_path / "Replica"), "--out", str(tmp_path / "o2"),
                              "--no-progress", "--zstd-level", "1", "--dedup-threshold", "0"])
    assert res.exit_code == 0, res.output
    assert load_manifest(tmp_path / "o2")["curation"] == {"kept": 3, "dropped": {}}


def test_target_count_inputs_are_counted(tmp_path):
    root = tmp_path / "in"
    for i in range(12):
        (root / "s").mkdir(parents=True, exist_ok=True)
        np.save(root / "s" / f"{i:03d}.npy", frame(200 + i))
    res = CliRunner().invoke(app, ["convert", "folder", str(root), "--out", str(tmp_path / "out"), "--no-progress",
                                   "--target-count", "5"])
    assert res.exit_code == 0, res.output
    man = load_manifest(tmp_path / "out")
    assert man["curation"] == {"kept": 5, "dropped": {"target_count": 7}}
