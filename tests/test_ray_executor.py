"""``--executor ray`` on a local Ray: the same work units, the same shard bytes as a local conversion."""
from __future__ import annotations

import time

import numpy as np
import pytest

import defm_data
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.format.manifest import load_manifest
from defm_data.format.shards import sha256_file

ray = pytest.importorskip("ray")


def _spec(out) -> ConvertSpec:
    # 6 units of 4 frames; tiny frames keep the conversion itself negligible next to Ray's start
    return ConvertSpec(source="synthetic", root=None, out=str(out), samples_per_shard=4, zstd_level=3,
                       options={"count": 24, "seed": 5, "width": 48, "height": 40})


def test_ray_conversion_equals_local_sample_for_sample(tmp_path, monkeypatch):
    monkeypatch.delenv("RAY_ADDRESS", raising=False)  # a local Ray, started and stopped by the executor
    assert not ray.is_initialized()
    t0 = time.perf_counter()
    local = convert(_spec(tmp_path / "local"), progress=False)
    t_local = time.perf_counter() - t0
    t0 = time.perf_counter()
    remote = convert(_spec(tmp_path / "ray"), executor="ray", progress=False)
    t_ray = time.perf_counter() - t0
    print(f"\nlocal {t_local:.2f} s, ray (incl. local Ray start/stop) {t_ray:.2f} s, {local.num_samples} samples")
    assert not ray.is_initialized()  # we started it, so we shut it down
    assert local.finished and remote.finished and remote.units_run == local.units_run == 6

    ml, mr = load_manifest(tmp_path / "local"), load_manifest(tmp_path / "ray")
    assert ml["num_samples"] == mr["num_samples"] == 24
    assert [s["path"] for s in ml["shards"]] == [s["path"] for s in mr["shards"]]
    for a, b in zip(ml["shards"], mr["shards"]):
        assert a == b  # path, count, bytes, sha256, first/last key
        assert sha256_file(tmp_path / "local" / a["path"]) == sha256_file(tmp_path / "ray" / b["path"]) == a["sha256"]
    assert ml["curation"] == mr["curation"] and ml["skipped"] == mr["skipped"]
    la, ra = list(defm_data.iter_samples(tmp_path / "local")), list(defm_data.iter_samples(tmp_path / "ray"))
    assert [s["key"] for s in la] == [s["key"] for s in ra]
    for a, b in zip(la, ra):
        np.testing.assert_array_equal(a["depth"], b["depth"])
        assert a["meta"] == b["meta"]
    assert (tmp_path / "ray" / "index.parquet").read_bytes() == (tmp_path / "local" / "index.parquet").read_bytes()


def test_driver_refuses_shards_it_cannot_see(tmp_path):
    from defm_data.convert.converter import ConversionError
    from defm_data.convert.executors.ray import _check_visible

    (tmp_path / "a.tar").write_bytes(b"x" * 10)
    _check_visible(tmp_path, {"unit": 0, "shards": [{"path": "a.tar", "bytes": 10}]})
    with pytest.raises(ConversionError, match="file system the driver shares"):
        _check_visible(tmp_path, {"unit": 3, "shards": [{"path": "b.tar", "bytes": 10}]})


def test_a_ray_task_computes_with_one_opencv_thread():
    """A task has one CPU: OpenCV's pool would burn the CPU of the tasks beside it. The setting ends with the task."""
    import cv2

    from defm_data.convert.executors.ray import _in_one_thread

    cv2.setNumThreads(2)
    try:
        assert _in_one_thread(lambda shared, task: (shared, task, cv2.getNumThreads()), "spec", 3) == ("spec", 3, 1)
        assert cv2.getNumThreads() == 2
    finally:
        cv2.setNumThreads(-1)
