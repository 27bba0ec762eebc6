"""``mde``: RGB folders and tars → depth through a real (tiny, randomly initialised) Depth Anything V2 checkpoint.

The checkpoint is written with ``save_pretrained`` and loaded by the converter exactly as a downloaded one would
be (``AutoModelForDepthEstimation`` / ``AutoImageProcessor`` from a directory). Expected depth is recomputed here
from the model's raw output for each image on its own, with the mapping written out in full.
"""
from __future__ import annotations

import gzip
import hashlib
import io
import json
import math
import shutil
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest

transformers = pytest.importorskip("transformers")
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

import defm_data  # noqa: E402
from defm_data.cli import app as cli_app  # noqa: E402
from defm_data.convert import units  # noqa: E402
from defm_data.convert.converter import ConversionError  # noqa: E402
from defm_data.convert.engine import ConvertSpec, convert  # noqa: E402
from defm_data.convert.sources.mde import (FlatPrediction, exp_pseudo_metric, minmax_normalise, output_size,  # noqa: E402
                           save_tiny_random_checkpoint)

torch.set_num_threads(1)
FAST = {"torch_threads": 1, "loader_threads": 2}


# ---------------------------------------------------------------------------------------------------------
# fixtures and the independent expectation

@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    return save_tiny_random_checkpoint(tmp_path_factory.mktemp("dav2") / "tiny-relative", kind="relative", seed=0)


@pytest.fixture(scope="module")
def metric_ckpt(tmp_path_factory) -> Path:
    return save_tiny_random_checkpoint(tmp_path_factory.mktemp("dav2m") / "tiny-metric", kind="metric",
                                       max_depth=20, seed=1)


_MODELS: dict[str, tuple] = {}


def _model(path: Path):
    if str(path) not in _MODELS:
        proc = transformers.AutoImageProcessor.from_pretrained(path, local_files_only=True)
        model = transformers.AutoModelForDepthEstimation.from_pretrained(path, local_files_only=True).eval()
        _MODELS[str(path)] = (proc, model)
    return _MODELS[str(path)]


def raw_prediction(path: Path, data: bytes) -> tuple[torch.Tensor, tuple[int, int]]:
    """The model's raw output for one encoded image, run alone (batch of one); and the image's H, W."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    rgb = np.ascontiguousarray(bgr[..., ::-1])
    proc, model = _model(path)
    with torch.no_grad():
        pred = model(pixel_values=proc(images=rgb, return_tensors="pt")["pixel_values"]).predicted_depth[0]
    return pred.float(), rgb.shape[:2]


def expected_depth(path: Path, data: bytes, *, metric: bool = False, max_side: int = 0) -> np.ndarray:
    raw, (h, w) = raw_prediction(path, data)
    long_side = min(max(h, w), max(raw.shape), max_side or 10**9)
    s = long_side / max(h, w)  # round half up
    size = (h, w) if long_side == max(h, w) else (int(h * s + 0.5), int(w * s + 0.5))
    r = raw if tuple(raw.shape) == size else F.interpolate(raw[None, None], size=size, mode="bilinear",
                                                           align_corners=False, antialias=True)[0, 0]
    if metric:
        return r.numpy()
    n = (r - r.min()) / (r.max() - r.min())  # relative inverse depth: n = 1 is the nearest pixel
    return (10.0 * torch.exp(-5.0 * n)).numpy()


def jpeg(rng: np.random.Generator, h: int, w: int, *, ext: str = ".jpg") -> bytes:
    """A smooth colour photo-like image (blurred noise over a gradient), encoded."""
    noise = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    ramp = np.linspace(0, 120, w, dtype=np.float32)[None, :, None]
    img = np.clip(cv2.GaussianBlur(noise, (0, 0), 2.0).astype(np.float32) * 0.6 + ramp, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


def samples_by_path(out: Path) -> dict[str, dict]:
    return {s["meta"]["origin"]["path"]: s for s in defm_data.iter_samples(out)}


def manifest(out: Path) -> dict:
    return json.loads((out / "manifest.json").read_text())


@pytest.fixture()
def imagenet(tmp_path) -> tuple[Path, dict[str, bytes]]:
    """ImageNet layout: INPUT/<wnid>/<wnid>_<n>.JPEG, plus the junk a real crawl holds."""
    rng = np.random.default_rng(0)
    root = tmp_path / "train"
    good: dict[str, bytes] = {}
    for wnid, sizes in (("n02085620", [(50, 90), (80, 60)]), ("n01440764", [(64, 64), (50, 90), (45, 70)])):
        (root / wnid).mkdir(parents=True)
        for i, (h, w) in enumerate(sizes):
            rel = f"{wnid}/{wnid}_{i}.JPEG"
            good[rel] = jpeg(rng, h, w)
            (root / rel).write_bytes(good[rel])
    (root / "n01440764" / "n01440764_9.JPEG").write_bytes(b"\xff\xd8 not really a jpeg")  # undecodable
    cv2.imwrite(str(root / "n01440764" / "tiny.png"), rng.integers(0, 255, (20, 24, 3), dtype=np.uint8))
    cv2.imwrite(str(root / "n02085620" / "blank.png"), np.full((60, 60, 3), 128, np.uint8))  # constant
    (root / "n02085620" / "._n02085620_0.JPEG").write_bytes(b"macOS resource fork")  # hidden: ignored
    (root / "n02085620" / "synsets.txt").write_text("not an image")
    return root, good


# ---------------------------------------------------------------------------------------------------------
# the mapping itself

def test_mapping_definition():
    n = torch.tensor([[0.0, 0.5], [1.0, 0.25]])
    d = exp_pseudo_metric(n)
    assert float(d[0, 0]) == pytest.approx(10.0)  # farthest
    assert float(d[1, 0]) == pytest.approx(10 * math.exp(-5), rel=1e-6)  # nearest: 0.0674 m
    assert float(d[0, 1]) == pytest.approx(10 * math.exp(-2.5), rel=1e-6)
    pred = torch.tensor([[2.0, 4.0], [6.0, 3.0]])  # inverse depth: 6 is nearest
    assert torch.allclose(minmax_normalise(pred), torch.tensor([[0.0, 0.5], [1.0, 0.25]]))
    with pytest.raises(FlatPrediction):
        minmax_normalise(torch.full((3, 3), 7.0))
    assert output_size((50, 90), (42, 70)) == (39, 70)  # long side of the prediction, the image's aspect
    assert output_size((50, 90), (420, 700)) == (50, 90)  # never upscaled past the image
    assert output_size((50, 90), (42, 70), max_side=30) == (17, 30)


def test_mapping_on_real_depth_anything_output(realdata):
    """DeFM's example drawers are Depth Anything V2 output (relative inverse depth as 0..255)."""
    grey = cv2.imread(str(realdata / "defm_examples" / "drawers" / "drawer_0.png"), cv2.IMREAD_GRAYSCALE)
    d = exp_pseudo_metric(minmax_normalise(torch.from_numpy(grey.astype(np.float32)))).numpy()
    assert d[grey == 255].max() == pytest.approx(10 * math.exp(-5), rel=1e-6)  # brightest = nearest
    assert d[grey == 0].min() == pytest.approx(10.0, rel=1e-6)
    order = np.argsort(grey.ravel(), kind="stable")
    assert np.all(np.diff(d.ravel()[order]) <= 0)  # brighter (nearer) is never deeper


# ---------------------------------------------------------------------------------------------------------
# end to end

def test_folder_through_cli(imagenet, ckpt, tmp_path):
    root, good = imagenet
    out = tmp_path / "set"
    res = CliRunner().invoke(cli_app, [
        "convert", "mde", str(root), "--model", str(ckpt), "--out", str(out), "--batch-size", "3",
        "--loader-threads", "2", "--torch-threads", "1", "--no-progress"])
    assert res.exit_code == 0, res.output
    got = samples_by_path(out)
    assert sorted(got) == sorted(good)
    sha = hashlib.sha256((ckpt / "model.safetensors").read_bytes()).hexdigest()
    for rel, data in good.items():
        s = got[rel]
        exp = expected_depth(ckpt, data)
        assert s["depth"].shape == exp.shape
        np.testing.assert_allclose(s["depth"], exp, rtol=1.5e-3)  # default float16 storage: ≤ 0.05 % + batching
        meta = s["meta"]
        wnid = rel.split("/")[0]
        assert meta["labels"] == {"class": {"n01440764": 0, "n02085620": 1}[wnid], "class_name": wnid}
        m = meta["extra"]["mde"]
        assert (m["model"], m["weights_sha256"], m["prediction"], m["mapping"]) == (str(ckpt), sha, "relative", "exp")
        assert m["revision"] is None and m["precision"] == "fp32"
        h, w = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape[:2]
        assert m["image_size"] == [h, w] and meta["intrinsics"] is None
        assert meta["depth_min"] == pytest.approx(10 * math.exp(-5), rel=1e-3) and meta["depth_max"] == 10.0
    # 90×50 input, processor size 70 (multiple of 14): prediction 42×70 → output 39×70 (input aspect)
    assert got["n02085620/n02085620_0.JPEG"]["depth"].shape == (39, 70)
    assert got["n01440764/n01440764_0.JPEG"]["depth"].shape == (64, 64)  # never above the image's own size
    skipped = manifest(out)["skipped"]
    assert {k: v["count"] for k, v in skipped.items()} == {"undecodable": 1, "too_small": 1, "constant_image": 1}
    assert "short side < 32" in skipped["too_small"]["examples"][0]
    assert "skipped constant_image: 1" in res.output


def _tar(path: Path, members: list[tuple[str, bytes]]) -> Path:
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tf:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            ti.mtime = 0
            tf.addfile(ti, io.BytesIO(data))
    return path


def test_tar_inputs_read_in_place(ckpt, tmp_path):
    rng = np.random.default_rng(1)
    root = tmp_path / "archives"
    (root / "wds").mkdir(parents=True)
    img = {k: jpeg(rng, h, w) for k, (h, w) in {"sa_2": (60, 90), "sa_10": (56, 56), "k0": (50, 80),
                                                     "k2": (70, 50), "k3": (60, 60)}.items()}
    png = jpeg(rng, 48, 64, ext=".png")
    sa_json = json.dumps({"image": {"image_id": 2, "width": 90, "height": 60}, "annotations": []}).encode()
    # SA-1B: jpg + json pairs, archive order is not name order
    _tar(root / "sa_000000.tar", [("sa_2.jpg", img["sa_2"]), ("sa_2.json", sa_json),
                                  ("sa_10.jpg", img["sa_10"]), ("sa_10.json", sa_json)])
    # webdataset: <key>.<ext>, .cls labels, a segmentation png that is not an input, a bad label
    _tar(root / "wds" / "shard-000000.tar", [
        ("x/k0.jpg", img["k0"]), ("x/k0.cls", b"3\n"), ("x/k1.png", png), ("x/k1.cls", b"7"),
        ("x/k1.seg.png", png), ("x/k2.jpg", img["k2"]), ("x/k3.jpg", img["k3"]), ("x/k3.cls", b"cat")])
    # a cut download: the first member is whole, the second ends early
    whole = _tar(tmp_path / "whole.tar", [("c0.jpg", img["k3"]), ("c1.jpg", img["k2"])]).read_bytes()
    (root / "cut.tar").write_bytes(whole[:512 + len(img["k3"]) + 1000])
    out = tmp_path / "set"
    with pytest.warns(UserWarning, match=r"cut\.tar: archive ends early after 2 members"):
        summary = convert(ConvertSpec(source="mde", root=str(root), out=str(out), float_storage="f32",
                                      options={"model": str(ckpt), "batch_size": 4, **FAST}), progress=False)
    assert summary.finished
    plan = (out / ".plan" / "items.txt").read_text().split("\n")
    assert plan == ["cut.tar::c0.jpg", "cut.tar::c1.jpg", "sa_000000.tar::sa_2.jpg", "sa_000000.tar::sa_10.jpg", "wds/shard-000000.tar::x/k0.jpg",
                    "wds/shard-000000.tar::x/k1.png", "wds/shard-000000.tar::x/k2.jpg", "wds/shard-000000.tar::x/k3.jpg"]
    got = samples_by_path(out)
    data = {"cut.tar::c0.jpg": img["k3"], "sa_000000.tar::sa_2.jpg": img["sa_2"], "sa_000000.tar::sa_10.jpg": img["sa_10"],
            "wds/shard-000000.tar::x/k0.jpg": img["k0"], "wds/shard-000000.tar::x/k1.png": png,
            "wds/shard-000000.tar::x/k2.jpg": img["k2"]}
    assert sorted(got) == sorted(data)
    for item, b in data.items():
        np.testing.assert_allclose(got[item]["depth"], expected_depth(ckpt, b), rtol=1e-4, atol=1e-6)
    assert got["wds/shard-000000.tar::x/k0.jpg"]["meta"]["labels"] == {"class": 3}
    assert got["wds/shard-000000.tar::x/k1.png"]["meta"]["labels"] == {"class": 7}
    assert got["wds/shard-000000.tar::x/k2.jpg"]["meta"]["labels"] == {}
    assert got["sa_000000.tar::sa_2.jpg"]["depth"].shape == (60, 90)  # prediction 70×112 > image: image size
    skipped = manifest(out)["skipped"]
    assert skipped["bad_label"]["count"] == 1
    assert skipped["unreadable"]["count"] == 1 and "c1.jpg: truncated" in skipped["unreadable"]["examples"][0]

    # one archive as the input; --tar-classes stem labels by the archive's name
    out2 = tmp_path / "one"
    convert(ConvertSpec(source="mde", root=str(root / "sa_000000.tar"), out=str(out2), float_storage="f32",
                        options={"model": str(ckpt), "tar_classes": "stem", **FAST}), progress=False)
    got2 = samples_by_path(out2)
    assert sorted(got2) == ["sa_000000.tar::sa_10.jpg", "sa_000000.tar::sa_2.jpg"]
    assert got2["sa_000000.tar::sa_2.jpg"]["meta"]["labels"] == {"class": 0, "class_name": "sa_000000"}
    np.testing.assert_array_equal(got2["sa_000000.tar::sa_2.jpg"]["depth"], got["sa_000000.tar::sa_2.jpg"]["depth"])


def test_interrupted_conversion_completes_identically(imagenet, ckpt, tmp_path, monkeypatch):
    root, good = imagenet
    spec = dict(source="mde", root=str(root), samples_per_shard=2, items_per_unit=4, float_storage="f32",
                options={"model": str(ckpt), "batch_size": 3, **FAST})
    clean = tmp_path / "clean"
    convert(ConvertSpec(out=str(clean), **spec), progress=False)

    from defm_data.converters.mde import Mde

    real_sample, calls = Mde._sample, {"n": 0}

    def dying_sample(self, p, depth):
        calls["n"] += 1
        if calls["n"] == 4:  # inside the second work unit
            raise KeyboardInterrupt
        return real_sample(self, p, depth)

    broken = tmp_path / "broken"
    units.reset_converter_cache()
    monkeypatch.setattr(Mde, "_sample", dying_sample)
    with pytest.raises(KeyboardInterrupt):
        convert(ConvertSpec(out=str(broken), **spec), progress=False)
    monkeypatch.setattr(Mde, "_sample", real_sample)
    assert not (broken / "manifest.json").exists() and (broken / "units" / "unit-000000.json").exists()
    units.reset_converter_cache()  # a fresh process: nothing cached from the first attempt
    resumed = convert(ConvertSpec(out=str(broken), **spec), progress=False)
    assert resumed.finished and resumed.units_done_before == 1
    tars = sorted(p.name for p in clean.glob("*.tar"))
    assert len(tars) >= 3 and tars == sorted(p.name for p in broken.glob("*.tar"))
    for name in tars:
        assert (clean / name).read_bytes() == (broken / name).read_bytes(), name
    a, b = manifest(clean), manifest(broken)
    assert a["shards"] == b["shards"] and a["skipped"] == b["skipped"]

    # batching only regroups the same per-image computation
    single = tmp_path / "single"
    convert(ConvertSpec(out=str(single), **{**spec, "options": {**spec["options"], "batch_size": 1}}), progress=False)
    s1, s3 = samples_by_path(single), samples_by_path(clean)
    assert sorted(s1) == sorted(s3) == sorted(good)
    for k in s1:
        np.testing.assert_allclose(s1[k]["depth"], s3[k]["depth"], rtol=1e-4, atol=1e-6)


def test_metric_checkpoint_and_max_side(ckpt, metric_ckpt, tmp_path):
    rng = np.random.default_rng(2)
    root = tmp_path / "photos"
    root.mkdir()
    data = {"a.jpg": jpeg(rng, 50, 90), "b.png": jpeg(rng, 80, 60, ext=".png")}
    for k, v in data.items():
        (root / k).write_bytes(v)
    out = tmp_path / "metric"
    convert(ConvertSpec(source="mde", root=str(root), out=str(out), float_storage="f32",
                        options={"model": str(metric_ckpt), **FAST}), progress=False)
    got = samples_by_path(out)
    for k, v in data.items():
        exp = expected_depth(metric_ckpt, v, metric=True)  # metres as predicted (sigmoid · max_depth)
        np.testing.assert_allclose(got[k]["depth"], exp, rtol=1e-4, atol=1e-5)
        assert 0 < exp.min() and exp.max() <= 20
        m = got[k]["meta"]["extra"]["mde"]
        assert (m["prediction"], m["mapping"], m["max_depth"]) == ("metric", "none", 20.0)
        assert got[k]["meta"]["labels"] == {}  # images directly in INPUT carry no class

    capped = tmp_path / "capped"
    convert(ConvertSpec(source="mde", root=str(root), out=str(capped), float_storage="f32",
                        options={"model": str(ckpt), "max_side": 30, **FAST}), progress=False)
    got = samples_by_path(capped)
    assert got["a.jpg"]["depth"].shape == (17, 30) and got["b.png"]["depth"].shape == (30, 23)
    for k, v in data.items():
        np.testing.assert_allclose(got[k]["depth"], expected_depth(ckpt, v, max_side=30), rtol=1e-4, atol=1e-6)

    res = CliRunner().invoke(cli_app, ["convert", "mde", str(root), "--model", str(metric_ckpt),
                                                 "--mapping", "exp", "--out", str(tmp_path / "x"), "--no-progress"])
    assert res.exit_code == 2 and "relative checkpoints" in res.output


def test_classes_file_grayscale_and_real_images(realdata, ckpt, tmp_path):
    root = tmp_path / "val"
    for cls in ("drawers", "other"):
        (root / cls).mkdir(parents=True)
    for name in ("drawer_0.png", "drawer_3.png"):  # real PNGs whose three channels are equal
        shutil.copy(realdata / "defm_examples" / "drawers" / name, root / "drawers" / name)
    (root / "other" / "c.jpg").write_bytes(jpeg(np.random.default_rng(3), 60, 60))
    classes = tmp_path / "classes.txt"
    classes.write_text("zebra\ndrawers\n")
    out = tmp_path / "set"
    convert(ConvertSpec(source="mde", root=str(root), out=str(out), float_storage="f32",
                        options={"model": str(ckpt), "classes": str(classes), **FAST}), progress=False)
    got = samples_by_path(out)
    assert sorted(got) == ["drawers/drawer_0.png", "drawers/drawer_3.png"]
    assert got["drawers/drawer_0.png"]["meta"]["labels"] == {"class": 1, "class_name": "drawers"}
    data = (root / "drawers" / "drawer_0.png").read_bytes()
    assert got["drawers/drawer_0.png"]["depth"].shape == (68, 112)  # 302×500 → 70×112 prediction
    np.testing.assert_allclose(got["drawers/drawer_0.png"]["depth"], expected_depth(ckpt, data), rtol=1e-4, atol=1e-6)
    assert manifest(out)["skipped"]["unknown_class"]["count"] == 1

    grey = tmp_path / "grey"
    convert(ConvertSpec(source="mde", root=str(root), out=str(grey),
                        options={"model": str(ckpt), "skip_grayscale": True, **FAST}), progress=False)
    m = manifest(grey)
    assert m["num_samples"] == 1 and m["skipped"]["grayscale"]["count"] == 2


def test_clear_errors(ckpt, tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    with pytest.raises(ConversionError, match="no such checkpoint directory"):
        convert(ConvertSpec(source="mde", root=str(root), out=str(tmp_path / "o"),
                            options={"model": str(tmp_path / "nope")}), progress=False)
    (tmp_path / "empty_ckpt").mkdir()
    with pytest.raises(ConversionError, match="no config.json"):
        convert(ConvertSpec(source="mde", root=str(root), out=str(tmp_path / "o"),
                            options={"model": str(tmp_path / "empty_ckpt")}), progress=False)
    with pytest.raises(ConversionError, match="--model"):
        convert(ConvertSpec(source="mde", root=str(root), out=str(tmp_path / "o"), options={}), progress=False)
    plain = _tar(tmp_path / "plain.tar", [("a.jpg", jpeg(np.random.default_rng(4), 40, 40))])
    (root / "packed.tar").write_bytes(gzip.compress(plain.read_bytes()))
    with pytest.raises(ConversionError, match=r"packed\.tar.*compressed"):
        convert(ConvertSpec(source="mde", root=str(root), out=str(tmp_path / "o"), options={"model": str(ckpt)}),
                progress=False)
    if not torch.cuda.is_available():
        with pytest.raises(ConversionError, match="--device cuda"):
            convert(ConvertSpec(source="mde", root=str(root), out=str(tmp_path / "o"),
                                options={"model": str(ckpt), "device": "cuda"}), progress=False)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gpu_matches_cpu(imagenet, ckpt, tmp_path):
    root, good = imagenet
    outs = {}
    for device, precision in (("cpu", "fp32"), ("cuda", "fp32"), ("cuda", "fp16")):
        out = tmp_path / f"{device}-{precision}"
        convert(ConvertSpec(source="mde", root=str(root), out=str(out), float_storage="f32",
                            options={"model": str(ckpt), "device": device, "precision": precision, "batch_size": 4}),
                progress=False)
        outs[(device, precision)] = samples_by_path(out)
    for k in good:
        ref = outs[("cpu", "fp32")][k]["depth"]
        np.testing.assert_allclose(outs[("cuda", "fp32")][k]["depth"], ref, rtol=1e-3, atol=1e-3)
        # fp16 autocast: n moves by ~1e-3, so D by ~0.5 %
        np.testing.assert_allclose(outs[("cuda", "fp16")][k]["depth"], ref, rtol=3e-2, atol=1e-2)
        assert outs[("cuda", "fp16")][k]["meta"]["extra"]["mde"]["precision"] == "fp16"
