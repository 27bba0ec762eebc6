"""The conversion engine: real frames through `folder`, determinism, workers, parts, resume after kill -9."""
from __future__ import annotations

import json
import shutil
import subprocess
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io

from _procs import CLI, kill_when

from defm_data import iter_samples
from defm_data.convert.converter import ConversionError
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.format.manifest import load_manifest, read_index
from defm_data.sets.verify import verify_set

REPO = Path(__file__).resolve().parents[1]


def _shard_bytes(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.glob("*.tar"))}


def _synth(out: Path, count: int = 40, **kw) -> ConvertSpec:
    return ConvertSpec(source="synthetic", root=None, out=str(out),
                       options={"count": count, "seed": 3, "width": 48, "height": 40, **kw.pop("options", {})},
                       samples_per_shard=kw.pop("samples_per_shard", 8), **kw)


def test_redwood_and_graspnet_exact_metres_through_folder(tmp_path, realdata):
    tree = tmp_path / "in"
    (tree / "redwood").mkdir(parents=True)
    for i in range(3):
        shutil.copy(realdata / f"open3d_rgbd/depth/0000{i}.png", tree / "redwood" / f"0000{i}.png")
    (tree / "graspnet").mkdir()
    shutil.copy(realdata / "graspnet/depth.png", tree / "graspnet" / "0000.png")
    out = tmp_path / "set"
    s = convert(ConvertSpec(source="folder", root=str(tree), out=str(out), options={"scale": 0.001}), progress=False)
    assert s.finished and s.num_samples == 4 and not s.skipped
    got = {json.loads(json.dumps(x["meta"]["origin"]))["path"]: x for x in iter_samples(out)}
    for rel in ["redwood/00000.png", "redwood/00001.png", "redwood/00002.png", "graspnet/0000.png"]:
        raw = cv2.imread(str(tree / rel), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16
        d = got[rel]["depth"]
        assert d.dtype == np.float32 and d.shape == raw.shape
        # exact: every pixel equals its millimetre value / 1000, rounded once to float32
        assert np.array_equal(d, (raw.astype(np.float64) / 1000.0).astype(np.float32))
        assert np.array_equal(d == 0, raw == 0)
    # spot values known from the files
    g = got["graspnet/0000.png"]
    meta = scipy.io.loadmat(realdata / "graspnet/meta.mat")
    assert float(np.squeeze(meta["factor_depth"])) == 1000.0
    assert g["meta"]["depth_max"] == pytest.approx(1.590, abs=1e-6)
    assert g["meta"]["valid_fraction"] == pytest.approx(float((cv2.imread(str(tree / "graspnet/0000.png"), -1) > 0).mean()), abs=1e-6)
    r = got["redwood/00000.png"]
    assert r["meta"]["depth_max"] <= 2.702 + 1e-6


def test_same_inputs_same_bytes_any_worker_count(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    convert(_synth(a), progress=False)
    convert(_synth(b), progress=False)
    convert(_synth(c), workers=2, progress=False)
    assert _shard_bytes(a) == _shard_bytes(b) == _shard_bytes(c)
    ma, mc = load_manifest(a), load_manifest(c)
    assert [s["sha256"] for s in ma["shards"]] == [s["sha256"] for s in mc["shards"]]
    assert read_index(a / "index.parquet").equals(read_index(c / "index.parquet"))


def test_parts_into_one_folder_equal_a_single_run(tmp_path):
    single, parted = tmp_path / "single", tmp_path / "parted"
    convert(_synth(single), progress=False)
    s0 = convert(_synth(parted), part="0/2", progress=False)
    assert not s0.finished and not (parted / "manifest.json").exists()
    s1 = convert(_synth(parted), part="1/2", progress=False)
    assert s1.finished
    assert _shard_bytes(single) == _shard_bytes(parted)
    with pytest.raises(ConversionError, match="i/N"):
        convert(_synth(tmp_path / "x"), part="3", progress=False)


def test_shards_readable_by_tarfile_and_webdataset(tmp_path):
    import webdataset as wds

    out = tmp_path / "s"
    convert(_synth(out, count=10), progress=False)
    tars = sorted(out.glob("*.tar"))
    with tarfile.open(tars[0]) as tf:
        names = tf.getnames()
        assert all(m.mtime == 0 and m.uid == 0 and m.mode == 0o444 for m in tf.getmembers())
    assert names[0].endswith(".json") and names[1].endswith(".depth.zst")
    ds = wds.WebDataset([str(t) for t in tars], shardshuffle=False)
    n = 0
    for sample in ds:
        assert set(sample) >= {"__key__", "json", "depth.zst"}
        meta = json.loads(sample["json"])
        assert meta["key"] == sample["__key__"]
        n += 1
    assert n == 10


def test_refuses_finished_set_without_overwrite(tmp_path):
    out = tmp_path / "s"
    convert(_synth(out, count=5), progress=False)
    with pytest.raises(ConversionError, match="--overwrite"):
        convert(_synth(out, count=5), progress=False)
    s = convert(_synth(out, count=6), overwrite=True, progress=False)
    assert s.num_samples == 6


def test_unfinished_conversion_with_other_options_is_refused(tmp_path):
    out = tmp_path / "s"
    convert(_synth(out, count=20), part="0/2", progress=False)
    with pytest.raises(ConversionError, match="different inputs or options"):
        convert(_synth(out, count=21), progress=False)


def test_broken_files_are_skipped_with_reasons(tmp_path):
    tree = tmp_path / "in"
    tree.mkdir()
    cv2.imwrite(str(tree / "good.png"), np.full((6, 8), 1000, np.uint16))
    (tree / "truncated.png").write_bytes(cv2.imencode(".png", np.full((6, 8), 7, np.uint16))[1].tobytes()[:40])
    (tree / "garbage.npy").write_bytes(b"not an npy file")
    np.save(tree / "pickle.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tree / "cube.npy", np.ones((2, 3, 4), np.float32))
    (tree / "empty.pfm").write_bytes(b"")
    cv2.imwrite(str(tree / "colour.png"), np.dstack([np.zeros((4, 4), np.uint8), np.ones((4, 4), np.uint8),
                                                     np.full((4, 4), 2, np.uint8)]))
    out = tmp_path / "set"
    s = convert(ConvertSpec(source="folder", root=str(tree), out=str(out), options={"scale": 0.001}), progress=False)
    assert s.num_samples == 1
    m = load_manifest(out)
    reasons = {r: v["count"] for r, v in m["skipped"].items()}
    assert sum(reasons.values()) == 6
    assert reasons.get("unreadable", 0) >= 4 and reasons.get("not_2d") == 1
    examples = [e for v in m["skipped"].values() for e in v["examples"]]
    assert any(e.startswith("pickle.npy") for e in examples)  # the file is named
    assert not list(out.glob(".*.tmp"))
    assert verify_set(out).ok


def _count_unit_records(out: Path) -> int:
    return len(list((out / "units").glob("unit-*.json"))) if (out / "units").exists() else 0


@pytest.mark.slow
def test_kill_minus_9_then_rerun_gives_identical_set(tmp_path):
    ref, victim = tmp_path / "ref", tmp_path / "victim"
    args = ["convert", "synthetic", "--count", "160", "--seed", "5", "--width", "64", "--height", "48",
            "--samples-per-shard", "8", "--no-progress"]
    subprocess.run(CLI + args + ["--out", str(ref)], check=True, capture_output=True)
    kill_when(args + ["--out", str(victim)], lambda: _count_unit_records(victim) >= 4)
    assert not (victim / "manifest.json").exists()
    done_before = _count_unit_records(victim)
    assert 0 < done_before < 20
    r = subprocess.run(CLI + args + ["--out", str(victim)], check=True, capture_output=True, text=True)
    assert "already done" in r.stdout
    assert _shard_bytes(ref) == _shard_bytes(victim)
    assert not list(victim.glob(".*.tmp"))
    mr, mv = load_manifest(ref), load_manifest(victim)
    assert mr["shards"] == mv["shards"] and mr["num_samples"] == mv["num_samples"] == 160
    assert verify_set(victim).ok


def test_target_count_keeps_exactly_n_inputs_chosen_by_hash(tmp_path):
    a = convert(_synth(tmp_path / "a", count=30, target_count=11), progress=False)
    b = convert(_synth(tmp_path / "b", count=30, target_count=11), workers=2, progress=False)
    assert a.num_samples == b.num_samples == 11
    assert load_manifest(tmp_path / "a")["curation"]["dropped"] == {"target_count": 19}
    assert _shard_bytes(tmp_path / "a") == _shard_bytes(tmp_path / "b")
    keys = {s["meta"]["origin"]["path"] for s in iter_samples(tmp_path / "a")}
    c = convert(_synth(tmp_path / "c", count=30, target_count=11, target_seed=1), progress=False)
    assert c.num_samples == 11 and keys != {s["meta"]["origin"]["path"] for s in iter_samples(tmp_path / "c")}


def test_stride_does_not_depend_on_unit_size(tmp_path):
    def kept(out: Path, unit: int) -> list[str]:
        convert(_synth(out, count=30, curation={"stride": 4}, items_per_unit=unit), progress=False)
        return sorted(s["meta"]["origin"]["path"] for s in iter_samples(out))

    a, b = kept(tmp_path / "a", 7), kept(tmp_path / "b", 30)
    assert a == b and len(a) == 9  # 30 frames in 3 regimes of 10; every 4th of each regime: 3 × 3
    m = load_manifest(tmp_path / "a")
    assert m["curation"]["dropped"]["stride"] == 21


def test_dry_run_writes_nothing_and_counts_target(tmp_path):
    out = tmp_path / "s"
    s = convert(_synth(out, count=20, target_count=12), dry_run=True, progress=False)
    assert s.num_samples == 12 and s.curation["dropped"] == {"target_count": 8}
    assert not out.exists()
    assert "nothing written" in s.lines()[0]


@pytest.mark.parametrize("source,glob", [("folder", "../*.png"), ("tartanair", "/etc/**/*.npy"),
                                         ("metagraspnet", "a/../../*.npz")])
def test_globs_may_not_leave_the_input_folder(tmp_path, source, glob):
    (tmp_path / "in").mkdir()
    with pytest.raises(ConversionError, match="must stay inside the input folder"):
        convert(ConvertSpec(source=source, root=str(tmp_path / "in"), out=str(tmp_path / "o"),
                            options={"glob": glob, **({"scale": 0.001} if source == "folder" else {})}), progress=False)
