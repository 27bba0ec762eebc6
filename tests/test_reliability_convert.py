"""Converting careless and hostile inputs: nothing of the user's is deleted, one bad file never stops a run, bombs
stay in bounded memory, nothing to do is not success, links and odd names follow one policy.

Every case goes through the real engine (and the real CLI where the exit status is the point).
"""
from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from defm_data import iter_samples
from defm_data.cli import app
from defm_data.convert.converter import ConversionError, NothingToConvert, all_converters
from defm_data.convert.engine import ConvertSpec, convert
from defm_data.convert.units import guard
from defm_data.format.manifest import load_manifest
from defm_data.format.outdir import OutputError, owned_files
from defm_data.sets.setops import build_set
from defm_data.sets.verify import verify_set

runner = CliRunner()


def cli(*args: str, code: int | None = 0) -> str:
    r = runner.invoke(app, [str(a) for a in args])
    if code is not None:
        assert r.exit_code == code, (r.exit_code, r.output, r.exception)
    return r.output


def imwrite(path: Path, arr: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), arr)
    return path


def png16(path: Path, value: int = 1500, shape: tuple[int, int] = (12, 16)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    arr = np.full(shape, value, np.uint16)
    arr[0, 0] = 0
    assert cv2.imwrite(str(path), arr)
    return path


def folder(root: Path, out: Path, **kw) -> ConvertSpec:
    return ConvertSpec(source="folder", root=str(root), out=str(out), options={"scale": 0.001, **kw.pop("options", {})},
                       curation={"min_valid_fraction": 0.0}, **kw)


def synth(out: Path, count: int = 12, seed: int = 1) -> ConvertSpec:
    return ConvertSpec(source="synthetic", root=None, out=str(out),
                       options={"count": count, "seed": seed, "width": 48, "height": 40}, samples_per_shard=4)


def shard_bytes(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(d.glob("*.tar"))}


def tree_snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def counts(table: dict) -> dict[str, int]:
    return {k: v["count"] for k, v in table.items()}


# ---------------------------------------------------------------------------------------------------------
# A. never delete what the tool did not write

def test_shard_onto_its_own_input_is_refused_and_the_set_survives(tmp_path):
    a = tmp_path / "a"
    convert(synth(a), progress=False)
    before = tree_snapshot(a)
    for out in (a, a / "inner"):
        with pytest.raises(OutputError, match="input"):
            build_set([a], out, overwrite=True)
    assert tree_snapshot(a) == before and verify_set(a).ok
    # a conversion part folder is an input too, without --overwrite
    part = tmp_path / "part"
    convert(synth(part), part="0/2", progress=False)
    before = tree_snapshot(part)
    with pytest.raises(OutputError, match="is the input"):
        build_set([part], part)
    assert tree_snapshot(part) == before


def test_convert_output_overlapping_its_input_is_refused_before_anything_is_touched(tmp_path):
    tree = tmp_path / "images"
    png16(tree / "a" / "0.png")
    (tree / "notes.txt").write_text("mine")
    before = tree_snapshot(tree)
    for out in (tree, tree / "set", tmp_path):
        with pytest.raises(OutputError, match="input"):
            convert(folder(tree, out), overwrite=True, progress=False)
    assert tree_snapshot(tree) == before and not (tree / "set").exists()
    # through a link: --out is a link to the input folder
    link = tmp_path / "link"
    link.symlink_to(tree)
    with pytest.raises(OutputError, match="is the input"):
        convert(folder(tree, link), overwrite=True, progress=False)
    assert tree_snapshot(tree) == before


def test_mde_output_onto_its_images_is_refused(tmp_path):
    from defm_data.convert.sources.mde import save_tiny_random_checkpoint

    ckpt = save_tiny_random_checkpoint(tmp_path / "ckpt", kind="relative", seed=0)
    images = tmp_path / "images"
    images.mkdir()
    tarpath = images / "shard-0000.tar"
    import tarfile

    with tarfile.open(tarpath, "w") as t:
        data = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8))[1].tobytes()
        info = tarfile.TarInfo("000.jpg")
        info.size = len(data)
        import io

        t.addfile(info, io.BytesIO(data))
    before = tree_snapshot(images)
    with pytest.raises(OutputError, match="is the input"):
        convert(ConvertSpec(source="mde", root=str(images), out=str(images), options={"model": str(ckpt)}),
                overwrite=True, progress=False)
    # the checkpoint is an input as well
    with pytest.raises(OutputError, match="input"):
        convert(ConvertSpec(source="mde", root=str(images), out=str(ckpt / "sub"), options={"model": str(ckpt)}),
                progress=False)
    assert tree_snapshot(images) == before


def test_non_empty_out_that_is_not_a_set_is_refused_saying_what_is_there(tmp_path):
    tree = tmp_path / "in"
    png16(tree / "0.png")
    out = tmp_path / "photos"
    out.mkdir()
    (out / "holiday.jpg").write_bytes(b"jpeg")
    (out / "old.tar").write_bytes(b"someone's archive")
    for overwrite in (False, True):
        with pytest.raises(OutputError, match=r"not a defm-data set \(2 entries: holiday.jpg, old.tar\)"):
            convert(folder(tree, out), overwrite=overwrite, progress=False)
        with pytest.raises(OutputError, match="not a defm-data set"):
            build_set([convert(synth(tmp_path / f"s{overwrite}"), progress=False).out], out, overwrite=overwrite)
    assert sorted(p.name for p in out.iterdir()) == ["holiday.jpg", "old.tar"]
    assert (out / "old.tar").read_bytes() == b"someone's archive"


def test_overwrite_removes_only_what_the_old_set_names(tmp_path):
    out = tmp_path / "set"
    convert(synth(out, count=12), progress=False)
    # the user's files inside the set folder: a note, a tar the manifest does not list, a folder
    (out / "README.txt").write_text("notes")
    (out / "extra-0000.tar").write_bytes(b"not ours")
    (out / "units" / "keep.txt").write_text("mine")
    (out / "analysis").mkdir()
    (out / "analysis" / "plot.png").write_bytes(b"png")
    convert(synth(out, count=6, seed=2), overwrite=True, progress=False)
    m = load_manifest(out)
    assert m["num_samples"] == 6 and verify_set(out).ok
    assert (out / "README.txt").read_text() == "notes" and (out / "extra-0000.tar").read_bytes() == b"not ours"
    assert (out / "units" / "keep.txt").exists() and (out / "analysis" / "plot.png").exists()
    assert sorted(p.name for p in out.glob("synthetic-*.tar")) == sorted(s["path"] for s in m["shards"])
    assert not (tmp_path / ".set.defm-staging").exists()
    assert "README.txt" not in owned_files(out) and "extra-0000.tar" not in owned_files(out)
    # a manifest that names files through a link, or outside the folder, never gets them deleted
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "photo.tar").write_bytes(b"precious")
    (out / "via").symlink_to(mine)
    m = load_manifest(out)
    m["shards"] += [{"path": "via/photo.tar", "num_samples": 0, "bytes": 8, "sha256": "0"},
                    {"path": "../mine/photo.tar", "num_samples": 0, "bytes": 8, "sha256": "0"}]
    (out / "manifest.json").write_text(json.dumps(m))
    assert not {"via/photo.tar", "../mine/photo.tar"} & set(owned_files(out))
    convert(synth(out, count=6, seed=2), overwrite=True, progress=False)
    assert (mine / "photo.tar").read_bytes() == b"precious"
    # shard --overwrite the same way
    build_set([out], tmp_path / "merged")
    (tmp_path / "merged" / "mine.txt").write_text("x")
    build_set([out], tmp_path / "merged", overwrite=True, samples_per_shard=2)
    assert (tmp_path / "merged" / "mine.txt").exists() and load_manifest(tmp_path / "merged")["num_samples"] == 6


def test_a_failed_overwrite_leaves_the_old_set_intact_and_a_rerun_completes_it(tmp_path):
    out = tmp_path / "set"
    args = ["convert", "synthetic", "--count", "160", "--seed", "5", "--width", "64", "--height", "48",
            "--samples-per-shard", "8", "--no-progress", "--out", str(out)]
    cmd = [sys.executable, "-m", "defm_data.cli"]
    subprocess.run(cmd + args[:3] + ["40"] + args[4:], check=True, capture_output=True)
    old = tree_snapshot(out)
    staging = tmp_path / ".set.defm-staging"
    proc = subprocess.Popen(cmd + args + ["--overwrite"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    import time

    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None and len(list((staging / "units").glob("*.json"))) < 3:
        time.sleep(0.01)
    assert proc.poll() is None, "the overwrite finished before it could be killed; make it longer"
    proc.kill()
    proc.wait()
    assert tree_snapshot(out) == old and verify_set(out).ok  # the old set, byte for byte
    r = subprocess.run(cmd + args + ["--overwrite"], check=True, capture_output=True, text=True)
    assert "already done" in r.stdout  # resumed in the staging folder
    ref = tmp_path / "ref"
    subprocess.run(cmd + args[:-1] + [str(ref)], check=True, capture_output=True)
    assert shard_bytes(out) == shard_bytes(ref) and load_manifest(out)["num_samples"] == 160
    assert not staging.exists() and verify_set(out).ok


def test_part_runs_into_one_folder_from_several_processes(tmp_path):
    out, ref = tmp_path / "parted", tmp_path / "ref"
    args = ["convert", "synthetic", "--count", "48", "--seed", "2", "--width", "48", "--height", "40",
            "--samples-per-shard", "4", "--no-progress"]
    cmd = [sys.executable, "-m", "defm_data.cli"]
    procs = [subprocess.Popen(cmd + args + ["--out", str(out), "--part", f"{i}/3"], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(3)]
    results = [p.communicate(timeout=300) + (p.returncode,) for p in procs]
    assert all(rc == 0 for *_, rc in results), results
    subprocess.run(cmd + args + ["--out", str(ref)], check=True, capture_output=True)
    assert shard_bytes(out) == shard_bytes(ref) and verify_set(out).ok


def test_overwrite_with_part_is_refused(tmp_path):
    out = tmp_path / "s"
    convert(synth(out), progress=False)
    with pytest.raises(ConversionError, match="--part"):
        convert(synth(out), overwrite=True, part="0/2", progress=False)
    assert verify_set(out).ok


# ---------------------------------------------------------------------------------------------------------
# B. one bad input never aborts a conversion: a zero-byte file in each converter's own layout

#: converter -> (where an input goes in its layout, options)
ZERO_BYTE_INPUTS: dict[str, tuple[str, dict]] = {
    "folder": ("a/depth.png", {"scale": 0.001}),
    "arkitscenes": ("raw/Training/41069021/lowres_depth/41069021_305.244.png", {}),
    "diml": ("outdoor/seq/depth/0001_depth.png", {"conf_threshold": 0.0}),
    "drivingstereo": ("train-depth-map/2018-07-09-16-11-56/2018-07-09-16-11-56_2018-07-09-16-11-56-502.png", {}),
    "droid": ("lab/episode_0/depth/left/000000.png", {}),
    "grandtour": ("mission/images/zed2i_depth/000000.png", {}),
    "graspnet": ("scenes/scene_0000/realsense/depth/0000.png", {}),
    "habitat": ("apartment/0000.npy", {}),
    "hypersim": ("ai_001_001/images/scene_cam_00_geometry_hdf5/frame.0000.depth_meters.hdf5", {}),
    "kitti": ("train/2011_09_26_drive_0001_sync/proj_depth/groundtruth/image_02/0000000005.png", {}),
    "metagraspnet": ("scene0/1.npz", {}),
    "nyu": ("bedroom_0001/d-1294439283.389690-2433470437.pgm", {}),
    "redwood": ("livingroom/depth/00000.png", {}),
    "replica": ("office0/results/depth000000.png", {}),
    "rosbag": ("drive.bag", {}),
    "scannet": ("scans/scene0000_00/scene0000_00.sens", {}),
    "sun3d": ("hotel/seq/depth/0000001-000000000000.png", {}),
    "sunrgbd": ("SUNRGBD/kv1/NYUdata/NYU0001/depth/NYU0001.png", {}),
    "tartanair": ("abandonedfactory/Easy/P000/depth_left/000000_left_depth.npy", {}),
    "tartanair2": ("ArchVizTinyHouseDay/Data_easy/P000/depth_lcam_front/000000_lcam_front_depth.png", {}),
    "tartanground": ("ForestEnv/Data_omni/P0000/depth_lcam_front/000000_lcam_front_depth.png", {}),
    "taskonomy": ("allensville/depth_zbuffer/point_0_view_0_domain_depth_zbuffer.png", {}),
    "tum": ("rgbd_dataset_freiburg1_xyz/depth/1305031102.160407.png", {}),
    "vkitti2": ("Scene01/clone/frames/depth/Camera_0/depth_00000.png", {}),
    "shift": ("train/front/depth.zip", {}),
    "mde": ("n01440764/0.JPEG", {}),
    "kitti-lidar": ("2011_09_26/2011_09_26_drive_0001_sync/velodyne_points/data/0000000000.bin",
                    {"projection": "range"}),
    "pointclouds": ("lab/000.pcd", {"projection": "range", "rows": 16, "cols": 64, "fov_up": 15.0, "fov_down": -15.0}),
}


def test_the_zero_byte_table_covers_every_converter_that_reads_files():
    readers = {name for name, cls in all_converters().items() if cls.needs_input}
    assert readers == set(ZERO_BYTE_INPUTS), readers ^ set(ZERO_BYTE_INPUTS)


#: converters that open these containers while enumerating: a broken one is skipped there, leaving nothing to do
LISTED_CONTAINERS = {"shift"}


@pytest.mark.parametrize("source", sorted(ZERO_BYTE_INPUTS))
def test_a_zero_byte_file_is_a_counted_skip_in_every_converter(tmp_path, source):
    rel, options = ZERO_BYTE_INPUTS[source]
    root = tmp_path / "in"
    (root / rel).parent.mkdir(parents=True)
    (root / rel).write_bytes(b"")
    if source == "mde":
        from defm_data.convert.sources.mde import save_tiny_random_checkpoint

        options = {"model": str(save_tiny_random_checkpoint(tmp_path / "ckpt", kind="relative", seed=0))}
    out = tmp_path / "out"
    spec = ConvertSpec(source=source, root=str(root), out=str(out), options=options)
    if source in LISTED_CONTAINERS:
        with pytest.raises(NothingToConvert, match=rf"passed over: 1 \w+ \(e\.g\. {rel}"):
            convert(spec, progress=False)
    else:
        summary = convert(spec, progress=False)
        assert summary.finished and summary.num_samples == 0
        assert summary.num_skipped == 1, summary.skipped
        ((reason, slot),) = summary.skipped.items()
        assert slot["examples"][0].startswith(rel)
        assert load_manifest(out)["skipped"] == summary.skipped
    # through the CLI: the run completes without a traceback; no samples (and --strict) is exit 1
    r = runner.invoke(app, ["convert", source, str(root), "--out", str(tmp_path / "cli"), "--no-progress",
                            "--strict", *_cli_options(options)])
    assert r.exit_code == 1 and "Traceback" not in r.output, r.output
    assert Path(rel).name in r.output


def _cli_options(options: dict) -> list[str]:
    out = []
    for k, v in options.items():
        out += [f"--{k.replace('_', '-')}", str(v)]
    return out


def test_inputs_that_are_not_what_their_names_say(tmp_path):
    root = tmp_path / "in"
    png16(root / "good.png")
    root.joinpath("npz.npy").write_bytes(_npz_bytes())  # an .npz saved under a .npy name
    root.joinpath("text.png").write_text("not a png")
    root.joinpath("trunc.png").write_bytes((root / "good.png").read_bytes()[:40])
    root.joinpath("empty.tiff").write_bytes(b"")
    root.joinpath("junk.pfm").write_bytes(b"Pf\n9999999 9999999\n-1.0\n" + b"\0" * 64)
    np.save(root / "object.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    summary = convert(folder(root, tmp_path / "out"), progress=False)
    assert summary.num_samples == 1
    got = counts(summary.skipped)
    assert sum(got.values()) == 6, summary.skipped
    assert got["empty_file"] == 1
    examples = [e for v in summary.skipped.values() for e in v["examples"]]
    assert any(e.startswith("npz.npy:") and ".npz saved under a .npy name" in e for e in examples)
    assert any(e.startswith("junk.pfm:") and "too_many_pixels" in k for k, v in summary.skipped.items()
               for e in v["examples"])
    # every example names its file once
    for e in examples:
        name = e.split(":", 1)[0]
        assert e.count(name) == 1, e


def _npz_bytes() -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, depth=np.ones((4, 4), np.float32))
    return buf.getvalue()


def test_environment_failures_still_stop_the_run():
    def failing(exc: BaseException):
        def gen():
            raise exc
            yield  # noqa: B901 - a generator
        return gen()

    for exc in (MemoryError(), KeyboardInterrupt(), OSError(28, "No space left on device"), ConversionError("x")):
        with pytest.raises(type(exc)):
            list(guard("item.png", failing(exc), {}))
    skipped: dict = {}
    for exc in (cv2.error("OpenCV(5) !buf.empty()"), AttributeError("'NpzFile' has no attribute 'dtype'"),
                UnicodeEncodeError("utf-8", "x", 0, 1, "surrogates not allowed"), OSError(5, "I/O error")):
        assert list(guard("item.png", failing(exc), skipped)) == []
    assert counts(skipped) == {"error_cv2_error": 1, "error_AttributeError": 1, "error_UnicodeEncodeError": 1,
                               "error_OSError": 1}


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_a_full_disk_stops_the_run_with_one_line_and_a_rerun_resumes(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=400k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        out = mnt / "set"
        args = ["convert", "synthetic", "--out", str(out), "--count", "200", "--width", "64", "--height", "48",
                "--samples-per-shard", "10", "--zstd-level", "1", "--no-progress"]
        r = runner.invoke(app, args)
        assert r.exit_code == 2, r.output
        assert "cannot write (No space left on device)" in r.output and "rerun the same command" in r.output
        assert "Traceback" not in r.output and not (out / "manifest.json").exists()
        done = len(list((out / "units").glob("*.json")))
        subprocess.run(["mount", "-o", "remount,size=8m", str(mnt)], check=True)
        r = runner.invoke(app, args)
        assert r.exit_code == 0, r.output
        assert f"{done} already done" in r.output and verify_set(out).ok
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
            pytest.fail("a file in the full folder was left open")


# ---------------------------------------------------------------------------------------------------------
# C. bombs refused within bounded memory

def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


@pytest.fixture(scope="module")
def png_bomb(tmp_path_factory) -> Path:
    """A valid 16-bit greyscale PNG of 20000×20000 zeros: 778 KB on disk, 800 MB decoded."""
    w = h = 20000
    z = zlib.compressobj(9)
    rows = b"\0" * ((1 + 2 * w) * 100)  # filter byte + row, 100 rows at a time
    idat = b"".join([z.compress(rows) for _ in range(h // 100)] + [z.flush()])
    data = (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0))
            + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b""))
    p = tmp_path_factory.mktemp("bomb") / "bomb.png"
    p.write_bytes(data)
    return p


def _npy_bomb(path: Path) -> Path:
    header = "{'descr': '<f4', 'fortran_order': False, 'shape': (100000, 100000), }"
    header = header + " " * (117 - len(header)) + "\n"  # magic + length + header = 128 bytes, as numpy aligns it
    path.write_bytes(b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode() + b"\0" * 72)
    assert path.stat().st_size == 200
    return path


_MEMORY_PROBE = textwrap.dedent("""
    import json, resource, sys
    limit = int(sys.argv[1])
    if limit:
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    from defm_data.convert.engine import ConvertSpec, convert
    s = convert(ConvertSpec(source="folder", root=sys.argv[2], out=sys.argv[3], options={"scale": 0.001}),
                progress=False)
    bag = None
    if len(sys.argv) > 4:  # the same PNG as a ROS compressedDepth payload
        from defm_data.convert.converter import SkipInput
        from defm_data.convert.sources.ros.compressed_depth import decode_compressed
        try:
            decode_compressed("16UC1; compressedDepth png", bytes(12) + open(sys.argv[4], "rb").read())
        except SkipInput as e:
            bag = e.reason
    peak = [l for l in open("/proc/self/status") if l.startswith("VmPeak")][0].split()[1]
    print(json.dumps({"samples": s.num_samples, "skipped": {k: v["count"] for k, v in s.skipped.items()},
                      "maxrss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      "vmpeak_mb": int(peak) / 1024, "bag": bag}))
""")


def _probe(limit: int, root: Path, out: Path, *extra: Path) -> dict:
    r = subprocess.run([sys.executable, "-c", _MEMORY_PROBE, str(limit), str(root), str(out), *map(str, extra)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_image_and_npy_bombs_are_refused_within_bounded_memory(tmp_path, png_bomb):
    clean, bombs = tmp_path / "clean", tmp_path / "bombs"
    for d in (clean, bombs):
        for i in range(3):
            png16(d / f"{i}.png", 1000 + i, (120, 160))
    shutil.copy(png_bomb, bombs / "bomb.png")
    _npy_bomb(bombs / "bomb.npy")
    ref = _probe(0, clean, tmp_path / "o1")
    # the same run with the bombs, under an address-space limit 512 MB above the clean run's peak: decoding the
    # PNG alone would take 800 MB, the .npy 37 GB
    limit = int((ref["vmpeak_mb"] + 512) * 2**20)
    got = _probe(limit, bombs, tmp_path / "o2", png_bomb)
    assert got["samples"] == ref["samples"] == 3
    assert got["skipped"] == {"too_many_pixels": 1, "truncated": 1}
    assert got["bag"] == "too_many_pixels"
    assert got["maxrss_mb"] < ref["maxrss_mb"] + 300, (got, ref)
    # raising the limit is an option; the .npy is refused by its size whatever the limit
    s = convert(folder(bombs, tmp_path / "o3", max_pixels=10), progress=False)
    assert counts(s.skipped) == {"too_many_pixels": 4, "truncated": 1}


# ---------------------------------------------------------------------------------------------------------
# F. nothing to do is not success

def test_a_converter_that_matches_nothing_says_what_it_expected_and_found(tmp_path):
    sel = tmp_path / "kitti" / "depth_selection" / "test_depth_prediction_anonymous" / "image"
    for i in range(3):
        png16(sel / f"{i:010d}.png")
    drive = tmp_path / "kitti" / "train" / "2011_09_26_drive_0001_sync" / "proj_depth" / "velodyne_raw" / "image_02"
    png16(drive / "0000000005.png")
    for strict in ([], ["--strict"]):
        out = cli("convert", "kitti", tmp_path / "kitti", "--out", tmp_path / "k", "--no-progress", *strict, code=1)
        assert "nothing to convert" in out and "found 4 .png files" in out
        assert "`**/proj_depth/groundtruth/image_0[23]/*.png`" in out and "Traceback" not in out
    assert not (tmp_path / "k").exists()
    tum = tmp_path / "tum" / "rgbd_dataset_freiburg1_xyz"
    (tum / "rgb").mkdir(parents=True)
    cv2.imwrite(str(tum / "rgb" / "1.png"), np.zeros((4, 4, 3), np.uint8))
    out = cli("convert", "tum", tmp_path / "tum", "--out", tmp_path / "t", "--no-progress", code=1)
    assert "found 1 .png file" in out and "depth" in out
    (tmp_path / "empty").mkdir()
    out = cli("convert", "folder", tmp_path / "empty", "--out", tmp_path / "e", "--no-progress", code=1)
    assert "the folder holds no files" in out
    with pytest.raises(NothingToConvert):
        convert(folder(tmp_path / "empty", tmp_path / "e"), dry_run=True, progress=False)


def test_stats_on_an_empty_set_is_an_error(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    (root / "x.png").write_bytes(b"")
    cli("convert", "folder", root, "--out", tmp_path / "s", "--scale", "0.001", "--no-progress", code=1)
    assert load_manifest(tmp_path / "s")["num_samples"] == 0
    out = cli("stats", tmp_path / "s", "--out", tmp_path / "st.json", "--no-progress", code=2)
    assert out.startswith("error: ") and "no samples" in out and not (tmp_path / "st.json").exists()


# ---------------------------------------------------------------------------------------------------------
# G. links, odd names, metadata files

def test_one_policy_for_links_metadata_and_odd_names(tmp_path):
    root = tmp_path / "in"
    scenes = root / "scenes"
    real = png16(scenes / "a" / "0.png", 1000)
    png16(scenes / "b" / "0.png", 2000)
    png16(root / "store" / "c" / "0.png", 2500)
    outside = png16(tmp_path / "elsewhere" / "far.png", 3000)
    (scenes / "linked").symlink_to(root / "store" / "c")  # a linked sub-folder inside the root: followed
    (scenes / "a" / "same.png").symlink_to(real)  # a second name for one file: kept once
    (scenes / "out.png").symlink_to(outside)  # leaves the root: skipped, unless allowed
    (scenes / "dangling.png").symlink_to(tmp_path / "nowhere.png")
    (scenes / "loop").symlink_to(scenes)  # a loop
    (scenes / "a" / "._0.png").write_bytes(b"\x00\x05\x16\x07AppleDouble")
    good = (scenes / "a" / "0.png").read_bytes()
    (scenes / "line\nbreak.png").write_bytes(good)
    with open(os.fsencode(scenes) + b"/bad\xffname.png", "wb") as f:  # not UTF-8 (OpenCV cannot even take the name)
        f.write(good)
    os.mkfifo(scenes / "pipe.png")  # opening it would block the conversion forever
    glob = {"glob": "scenes/**/*.png"}
    s = convert(folder(root, tmp_path / "o1", options=glob), progress=False)
    origins = sorted(x["meta"]["origin"]["path"] for x in iter_samples(tmp_path / "o1"))
    assert origins == ["scenes/a/0.png", "scenes/b/0.png", "scenes/linked/0.png"]
    assert counts(s.skipped) == {"link_outside_root": 1, "dangling_link": 1, "link_loop": 1, "bad_name": 2,
                                 "not_a_file": 1}
    assert counts(s.ignored) == {"macos_metadata": 1, "same_file": 1}
    m = load_manifest(tmp_path / "o1")
    assert counts(m["ignored"]) == counts(s.ignored) and counts(m["skipped"]) == counts(s.skipped)
    assert any("--follow-external-links" in e for e in m["skipped"]["link_outside_root"]["examples"])
    assert any("\\xff" in e for e in m["skipped"]["bad_name"]["examples"])
    s2 = convert(folder(root, tmp_path / "o2", options=glob, follow_external_links=True), progress=False)
    assert "scenes/out.png" in {x["meta"]["origin"]["path"] for x in iter_samples(tmp_path / "o2")}
    assert "link_outside_root" not in s2.skipped
    # macOS metadata alone never fails --strict
    mac = tmp_path / "mac"
    png16(mac / "0.png")
    (mac / "._0.png").write_bytes(b"\x00\x05\x16\x07")
    out = cli("convert", "folder", mac, "--out", tmp_path / "o3", "--scale", "0.001", "--strict", "--no-progress")
    assert "ignored macos_metadata: 1" in out


def test_tartanair_apple_double_files_are_ignored_not_unreadable(tmp_path):
    cam = tmp_path / "in" / "abandonedfactory" / "Easy" / "P000" / "depth_left"
    cam.mkdir(parents=True)
    np.save(cam / "000000_left_depth.npy", np.tile(np.linspace(1, 9, 640, dtype=np.float32), (480, 1)))
    (cam / "._000000_left_depth.npy").write_bytes(b"\x00\x05\x16\x07\x00\x02\x00\x00Mac OS X")
    out = cli("convert", "tartanair", tmp_path / "in", "--out", tmp_path / "o", "--strict", "--no-progress")
    assert "converted: 1 samples" in out and "ignored macos_metadata: 1" in out


# ---------------------------------------------------------------------------------------------------------
# I. real-data gaps

def test_kitti_depth_selection_layout_with_per_image_intrinsics(tmp_path):
    sel = tmp_path / "kitti" / "depth_selection" / "val_selection_cropped"
    name = "2011_09_26_drive_0002_sync_{}_0000000005_image_02"
    gt = np.zeros((352, 1216), np.uint16)
    gt[200:210, 100:300] = 256 * 12 + 7  # 12.02734375 m
    imwrite(sel / "groundtruth_depth" / (name.format("groundtruth_depth") + ".png"), gt)
    vel = gt.copy()
    vel[::2] = 0
    imwrite(sel / "velodyne_raw" / (name.format("velodyne_raw") + ".png"), vel)
    (sel / "intrinsics").mkdir()
    (sel / "intrinsics" / (name.format("image") + ".txt")).write_text(
        "721.5377 0.0 596.5593 0.0 721.5377 149.854 0.0 0.0 1.0\n")
    test = tmp_path / "kitti" / "depth_selection" / "test_depth_completion_anonymous"
    imwrite(test / "velodyne_raw" / "0000000000.png", vel)
    (test / "intrinsics").mkdir()
    (test / "intrinsics" / "0000000000.txt").write_text("700 0 600 0 701 150 0 0 1\n")
    s = convert(ConvertSpec(source="kitti", root=str(tmp_path / "kitti"), out=str(tmp_path / "o"),
                            options={"maps": "both"}, curation={"min_valid_fraction": 0.0}, float_storage="f32"),
                progress=False)
    assert s.num_samples == 3 and not s.skipped
    got = {f"{Path(x['meta']['origin']['path']).parent.name}/{x['meta']['split']}": x
           for x in iter_samples(tmp_path / "o")}
    g = got["groundtruth_depth/val"]
    assert g["meta"]["intrinsics"] == {"fx": 721.5377, "fy": 721.5377, "cx": 596.5593, "cy": 149.854}
    assert np.array_equal(g["depth"], gt.astype(np.float32) / np.float32(256))
    assert g["meta"]["sensor"] == "velodyne-hdl64e-accumulated" and g["meta"]["extra"]["camera"] == "image_02"
    assert got["velodyne_raw/val"]["meta"]["sensor"] == "velodyne-hdl64e"
    t = got["velodyne_raw/test"]
    assert t["meta"]["intrinsics"] == {"fx": 700.0, "fy": 701.0, "cx": 600.0, "cy": 150.0}


def test_taskonomy_fov_option_for_frames_without_point_info(tmp_path):
    d = tmp_path / "tk" / "allensville" / "depth_euclidean"
    dist = np.full((64, 64), 512 * 4, np.uint16)  # 4 m along every ray
    imwrite(d / "point_0_view_0_domain_depth_euclidean.png", dist)
    opts = {"domain": "euclidean"}
    s = convert(ConvertSpec(source="taskonomy", root=str(tmp_path / "tk"), out=str(tmp_path / "a"), options=opts),
                progress=False)
    assert counts(s.skipped) == {"missing_fov": 1} and "--fov" in s.skipped["missing_fov"]["examples"][0]
    s = convert(ConvertSpec(source="taskonomy", root=str(tmp_path / "tk"), out=str(tmp_path / "b"),
                            options={**opts, "fov": 90.0}, float_storage="f32"), progress=False)
    (x,) = list(iter_samples(tmp_path / "b"))
    f = 32 / np.tan(np.radians(45))  # (W/2) / tan(fov/2)
    assert x["meta"]["intrinsics"]["fx"] == pytest.approx(f) and x["meta"]["extra"]["fov_from"] == "--fov"
    v, u = np.mgrid[0:64, 0:64]
    planar = 4.0 / np.sqrt(((u - 31.5) / f) ** 2 + ((v - 31.5) / f) ** 2 + 1)
    np.testing.assert_allclose(x["depth"], planar.astype(np.float32), rtol=1e-6)
    with pytest.raises(ConversionError, match="--fov"):
        convert(ConvertSpec(source="taskonomy", root=str(tmp_path / "tk"), out=str(tmp_path / "c"),
                            options={**opts, "fov": 200.0}), progress=False)


def test_graspnet_keeps_uncalibrated_frames_when_asked(tmp_path):
    png16(tmp_path / "gn" / "scenes" / "scene_0001" / "kinect" / "depth" / "0000.png", 800, (72, 128))
    spec = dict(source="graspnet", root=str(tmp_path / "gn"), curation={"min_valid_fraction": 0.0})
    s = convert(ConvertSpec(out=str(tmp_path / "a"), **spec), progress=False)
    assert counts(s.skipped) == {"missing_calibration": 1}
    assert "--keep-uncalibrated" in s.skipped["missing_calibration"]["examples"][0]
    s = convert(ConvertSpec(out=str(tmp_path / "b"), options={"keep_uncalibrated": True}, **spec), progress=False)
    (x,) = list(iter_samples(tmp_path / "b"))
    assert s.num_samples == 1 and x["meta"]["intrinsics"] is None and x["meta"]["sensor"] == "azure-kinect"


def test_folder_records_an_unknown_sensor_as_null_and_documents_pgm(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    body = np.array([[1000, 2000], [0, 65535]], ">u2").tobytes()
    (root / "d.pgm").write_bytes(b"P5\n2 2\n65535\n" + body)
    convert(folder(root, tmp_path / "o", options={"invalid": [65535]}), progress=False)
    (x,) = list(iter_samples(tmp_path / "o"))
    assert x["meta"]["sensor"] is None
    assert np.array_equal(x["depth"], np.array([[1.0, 2.0], [0.0, 0.0]], np.float32))
    assert ".pgm" in cli("convert", "folder", "--help")


def test_redwood_defaults_only_in_its_documented_layout(tmp_path):
    root = tmp_path / "rw"
    png16(root / "livingroom" / "depth" / "00000.png", 1200, (480, 640))
    png16(root / "exports" / "kinect_depthmaps" / "00000.png", 1200, (480, 640))
    png16(root / "livingroom1-depth-clean" / "00000.png", 1200, (480, 640))
    convert(ConvertSpec(source="redwood", root=str(root), out=str(tmp_path / "o")), progress=False)
    got = {x["meta"]["origin"]["path"]: x["meta"]["intrinsics"] for x in iter_samples(tmp_path / "o")}
    primesense = {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}
    assert got == {"livingroom/depth/00000.png": primesense, "livingroom1-depth-clean/00000.png": primesense,
                   "exports/kinect_depthmaps/00000.png": None}
