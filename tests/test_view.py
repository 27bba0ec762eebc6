"""defm-data view: the .rrd read back with rerun-sdk's own reader holds every frame, a Pinhole from the record's
intrinsics, depth buffers equal to the samples' metres, and frames without a pinhole camera as images only."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from _setmaker import make_set
from defm_data.cli import app
from defm_data.report.view import BLOCK, pinhole_problem
from defm_data.sets.reader import iter_samples

rr = pytest.importorskip("rerun", reason="rerun-sdk (the view extra) is not installed")
from rerun.chunk import RrdReader  # noqa: E402

runner = CliRunner()


def _columns(path) -> dict[str, dict[str, list]]:
    """Every entity's columns (component → values in sample order), from the recording file."""
    out: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        rb = chunk.to_record_batch()
        if "sample" not in rb.schema.names:
            continue
        ent = out.setdefault(chunk.entity_path, {})
        order = np.argsort(rb.column("sample").to_numpy())
        for name in rb.schema.names:
            ent.setdefault(name, []).extend(rb.column(name).take(order).to_pylist())
    return out


def test_view_writes_frames_under_a_pinhole_and_images_without_one(tmp_path, synthetic_set):
    synth = synthetic_set(tmp_path, "synth", BLOCK + 6, 4)  # more than one block of columns
    plain = make_set(tmp_path / "plain", "plain", [3, 2])  # no intrinsics
    mix = tmp_path / "mix.yaml"
    mix.write_text(yaml.safe_dump({"sources": [{"name": "synth", "path": str(synth), "weight": 1},
                                               {"name": "plain set", "path": str(plain), "weight": 1}]}))
    out = tmp_path / "set.rrd"
    r = runner.invoke(app, ["view", str(mix), "--out", str(out), "--no-progress"])
    assert r.exit_code == 0, r.output
    assert f"{BLOCK + 6} frames" in r.output and "(5 as images only" in r.output
    cols = _columns(out)
    assert set(cols) == {"/synth/camera", "/synth/camera/depth", "/synth/record", "/plain_set/image/depth",
                         "/plain_set/record"}
    depth = cols["/synth/camera/depth"]
    assert depth["sample"] == list(range(BLOCK + 6))
    samples = list(iter_samples(synth))
    j = BLOCK + 2  # a frame of the second block
    s = samples[j]
    fmt = depth["DepthImage:format"][j][0]
    assert (fmt["width"], fmt["height"]) == (s["depth"].shape[1], s["depth"].shape[0])
    buf = np.frombuffer(bytes(depth["DepthImage:buffer"][j][0]), np.float32).reshape(s["depth"].shape)
    assert np.array_equal(buf, s["depth"]) and depth["DepthImage:meter"][j] == [1.0]
    k = s["meta"]["intrinsics"]
    m = np.asarray(cols["/synth/camera"]["Pinhole:image_from_camera"][j][0]).reshape(3, 3)
    # rerun stores the 3x3 column-major
    assert np.allclose(m, [[k["fx"], 0, 0], [0, k["fy"], 0], [k["cx"], k["cy"], 1]])
    text = cols["/synth/record"]["TextDocument:text"][j][0]
    assert text.startswith(s["key"]) and json.loads(text.split("\n\n", 1)[1]) == s["meta"]
    plain_depth = cols["/plain_set/image/depth"]
    assert len(plain_depth["sample"]) == 5 and "no intrinsics" in cols["/plain_set/record"]["TextDocument:text"][0][0]
    r = runner.invoke(app, ["view", str(synth), "--out", str(tmp_path / "few.rrd"), "--limit", "3", "--no-progress"])
    assert r.exit_code == 0 and len(_columns(tmp_path / "few.rrd")["/synthetic/camera/depth"]["sample"]) == 3


@pytest.mark.parametrize("meta, why", [
    ({"depth_type": "planar", "intrinsics": {"fx": 1}}, None),
    ({"depth_type": "planar", "intrinsics": None}, "no intrinsics"),
    ({"depth_type": "ray", "intrinsics": {"fx": 1}}, "not planar"),
    ({"depth_type": "range", "intrinsics": None,  # a LiDAR range image, as FORMAT.md's projection models write it
      "projection": {"model": "spherical", "rows": 64, "cols": 1024, "fov_up_deg": 3.0, "fov_down_deg": -25.0,
                     "azimuth_start_deg": 180.0}}, "range image 64x1024"),
])
def test_which_frames_get_a_pinhole(meta, why):
    got = pinhole_problem(meta)
    assert (got is None) if why is None else (why in got)


def test_view_bad_input_is_one_line(tmp_path):
    r = runner.invoke(app, ["view", str(tmp_path / "nope"), "--out", str(tmp_path / "x.rrd")])
    assert r.exit_code == 2 and r.output.startswith("error: ") and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.rrd").exists()
