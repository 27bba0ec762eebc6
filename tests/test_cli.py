"""The data-plane CLI end to end: convert, verify (a flipped byte), strict, shard, inspect, preview, cli.md."""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

import cv2
import numpy as np
from typer.testing import CliRunner

from defm_data import iter_samples
from defm_data.cli import app
from defm_data.format.manifest import load_manifest

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _run(*args: str, code: int = 0) -> str:
    r = runner.invoke(app, list(args))
    assert r.exit_code == code, (r.exit_code, r.output, r.exception)
    return r.output


def _synth(out: Path, count: int = 30, *extra: str) -> None:
    _run("convert", "synthetic", "--out", str(out), "--count", str(count), "--width", "40", "--height", "32",
         "--samples-per-shard", "10", "--no-progress", *extra)


def test_convert_verify_and_flipped_byte(tmp_path):
    out = tmp_path / "s"
    _synth(out)
    assert "OK: 3 shards, 30 samples" in _run("verify", str(out), "--no-progress")
    shard = sorted(out.glob("*.tar"))[1]
    data = bytearray(shard.read_bytes())
    data[2000] ^= 0x40  # one bit, inside a sample
    shard.write_bytes(bytes(data))
    output = _run("verify", str(out), "--no-progress", code=1)
    assert "sha256" in output and shard.name in output and "FAILED" in output


def test_strict_fails_on_skips_and_names_the_file(tmp_path):
    tree = tmp_path / "in"
    tree.mkdir()
    cv2.imwrite(str(tree / "ok.png"), np.full((4, 4), 1000, np.uint16))
    (tree / "bad.png").write_bytes(b"\x89PNG broken")
    out = _run("convert", "folder", str(tree), "--out", str(tmp_path / "s"), "--scale", "0.001", "--strict",
               "--no-progress", code=1)
    assert "bad.png" in out and "unreadable" in out
    assert load_manifest(tmp_path / "s")["num_samples"] == 1


def test_folder_options_invalid_and_glob(tmp_path):
    tree = tmp_path / "in"
    (tree / "d").mkdir(parents=True)
    cv2.imwrite(str(tree / "d" / "a.png"), np.array([[65535, 2000]], np.uint16))
    cv2.imwrite(str(tree / "skip.png"), np.array([[1, 2]], np.uint16))
    _run("convert", "folder", str(tree), "--out", str(tmp_path / "s"), "--scale", "0.0002", "--invalid", "65535",
         "--glob", "d/*.png", "--fx", "100", "--no-progress", "--min-valid-fraction", "0")
    (s,) = list(iter_samples(tmp_path / "s"))
    assert np.array_equal(s["depth"], np.array([[0, 0.4]], np.float32))
    assert s["meta"]["intrinsics"] == {"fx": 100.0, "fy": 100.0, "cx": 0.5, "cy": 0.0}


def test_shard_merge_split_subsample_repack(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    _synth(a, 30)
    _run("convert", "synthetic", "--out", str(b), "--count", "20", "--seed", "9", "--width", "40", "--height", "32",
         "--no-progress")
    out = _run("shard", str(a), str(b), "--out", str(tmp_path / "m"), "--samples-per-shard", "7",
               "--val-fraction", "0.2", "--val-out", str(tmp_path / "v"), "--seed", "1")
    assert "out: 40 samples in 6 shards" in out and "val: 10 samples" in out
    keys_m = {s["key"] for s in iter_samples(tmp_path / "m")}
    keys_v = {s["key"] for s in iter_samples(tmp_path / "v")}
    all_keys = {s["key"] for s in iter_samples(a)} | {s["key"] for s in iter_samples(b)}
    assert not keys_m & keys_v and keys_m | keys_v == all_keys
    _run("shard", str(tmp_path / "m"), "--out", str(tmp_path / "sub"), "--target-count", "12")
    assert load_manifest(tmp_path / "sub")["num_samples"] == 12
    # copied member for member: decoded depth identical
    orig = {s["key"]: s["depth"] for s in iter_samples(a)}
    for s in iter_samples(tmp_path / "sub"):
        if s["key"] in orig:
            assert np.array_equal(s["depth"], orig[s["key"]])
    assert "OK" in _run("verify", str(tmp_path / "sub"), "--no-progress")
    _run("shard", str(a), str(a), "--out", str(tmp_path / "dup"), code=2)


def test_inspect_and_preview(tmp_path):
    out = tmp_path / "s"
    _synth(out, 12)
    text = _run("inspect", str(out))
    assert "12 in 2 shards" in text and "depth_median" in text and "labels" in text
    _run("preview", str(out), "--out", str(tmp_path / "p.png"), "--n", "8")
    img = cv2.imread(str(tmp_path / "p.png"))
    assert img is not None and img.shape[0] > 100 and img.std() > 10
    assert "no manifest.json" in _run("inspect", str(tmp_path), code=2)


def test_convert_list_names_every_source():
    out = _run("convert", "--list")
    assert re.search(r"^folder\s", out, re.M) and re.search(r"^synthetic\s", out, re.M)


def test_cli_md_is_current():
    from defm_data.cli.docs import render

    assert (REPO / "cli.md").read_text() == render(), "cli.md is stale: run `make cli-doc`"


def test_every_subpackage_is_packaged():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {"defm_data." + ".".join(p.parent.relative_to(REPO / "defm_data").parts)
             for p in (REPO / "defm_data").rglob("__init__.py") if p.parent != REPO / "defm_data"}
    found |= {"defm_data", "defm_data.converters"}
    assert found <= listed, f"add to pyproject.toml packages: {sorted(found - listed)}"


def test_stats_and_stream_commands(tmp_path):
    import json

    a, b = tmp_path / "a", tmp_path / "b"
    _synth(a, 12)
    _run("convert", "synthetic", "--out", str(b), "--count", "8", "--seed", "4", "--width", "40", "--height", "32",
         "--no-progress")
    mix = tmp_path / "mix.yaml"
    mix.write_text(f"seed: 1\nepoch_samples: 40\nsources:\n  - {{name: a, path: {a}, weight: 3}}\n"
                   f"  - {{name: b, path: {b}, weight: 1}}\n")
    out = _run("stats", str(mix), "--out", str(tmp_path / "st" / "stats.json"), "--no-progress")
    assert "mean [" in out and (tmp_path / "st" / "stats.png").exists()
    st = json.loads((tmp_path / "st" / "stats.json").read_text())
    assert len(st["mean"]) == 3 and len(st["std"]) == 3 and set(st["per_source"]) == {"a", "b"}
    out = _run("stream", str(mix), "--world-size", "2", "--show", "4")
    assert "reads 20" in out, out
    assert re.search(r"^\s+a\s.*quota\s+30\b", out, re.M) and re.search(r"^\s+b\s.*quota\s+10\b", out, re.M), out
    assert "error" in _run("stream", str(tmp_path / "nope.yaml"), code=2)
