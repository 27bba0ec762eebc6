"""The one depth -> model-input path in its two orders, which encoders default to which, the model registry, and
exports refused by their weights' header before anything is built."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
import torch
from torchvision.transforms.v2 import functional as TF

from defm_data.data.resample import resize_nearest
from defm_data.data.transforms import DEFM_MEAN, DEFM_STD, log1p3, prepare_input
from defm_data.models import create_model, list_models
from defm_data.models.exports import EncoderLoadError, export_encoder
from defm_data.models.loading import load_encoder
from defm_data.models.registry import UnknownModelError

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def frame(realdata) -> np.ndarray:
    """A real 480x640 depth frame with holes (TUM, 1/5000 m)."""
    raw = cv2.imread(str(realdata / "open3d_rgbd" / "other_formats" / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    d = raw.astype(np.float32) / 5000.0
    assert d.shape == (480, 640) and 0.1 < (d == 0).mean() < 0.5
    return d


def release_pipeline(depth: np.ndarray, size: int, pad: int = 1) -> torch.Tensor:
    """The release's inference order written with torchvision itself: the channels at native size, Resize
    (bilinear, antialias), Normalize, zero padding on the right and bottom."""
    x = log1p3(torch.from_numpy(depth), "defm", normalize=False)
    x = TF.resize(x, [size, size], interpolation=TF.InterpolationMode.BILINEAR, antialias=True)
    x = TF.normalize(x, list(DEFM_MEAN), list(DEFM_STD))
    ph, pw = (-size) % pad, (-size) % pad
    return TF.pad(x, [0, 0, pw, ph], fill=0.0)[None]


def test_metres_order_resizes_metres_then_transforms(frame):
    got = prepare_input([frame], 224, "defm", order="metres")
    want = log1p3(torch.from_numpy(resize_nearest(frame, 224, 224)[None]), "defm")
    assert torch.equal(got, want)


def test_release_order_is_the_authors_pipeline(frame):
    assert torch.equal(prepare_input([frame], 224, "defm", order="release"), release_pipeline(frame, 224))
    padded = prepare_input([frame], 200, "defm", order="release", pad_multiple=32)
    assert padded.shape == (1, 3, 224, 224) and torch.equal(padded, release_pipeline(frame, 200, pad=32))
    assert (padded[..., 200:, :] == 0).all() and (padded[..., :, 200:] == 0).all()


def test_the_orders_agree_without_a_resize_and_differ_with_one(frame):
    crop = frame[:224, 100:324]
    a, b = (prepare_input([crop], 224, "defm", order=o) for o in ("metres", "release"))
    assert torch.equal(a, b)
    a, b = (prepare_input([frame], 224, "defm", order=o) for o in ("metres", "release"))
    diff = (a - b).abs()
    assert diff.max() > 1.0  # holes and edges: nearest metres vs blended channels
    assert float(diff.mean()) > 0.01


def test_released_models_default_to_the_release_order(frame, tmp_path):
    released = load_encoder("defm_resnet18")
    assert released.input_order == "release" and released.preset == "defm"
    x = released.prepare([frame], 224)
    assert torch.equal(x, release_pipeline(frame, 224))
    assert released.prepare([frame], 200).shape[-1] == 224  # the CNN's input is padded to 32
    ours = load_encoder("resnet18", width_mult=0.25)
    assert ours.input_order == "metres"
    assert torch.equal(ours.prepare([frame], 64), prepare_input([frame], 64, "defm", order="metres"))
    export_encoder(tmp_path / "e", ours.model, name="resnet18", input_size=64)
    assert load_encoder(tmp_path / "e").input_order == "metres"
    assert load_encoder(tmp_path / "e", input_order="release").input_order == "release"


def test_one_registry_maps_every_name_to_a_constructor():
    students = list_models(student=True)
    assert {"resnet18", "regnet_y_400mf", "efficientnet_b0", "vit_s14"} <= set(students)
    assert list_models(release=True) == sorted(["defm_vit_s14", "defm_vit_l14", *(
        f"defm_{n}" for n in ("resnet18", "resnet34", "resnet50", "regnet_y_400mf", "regnet_y_800mf",
                              "regnet_y_1_6gf", "efficientnet_b0", "efficientnet_b2", "efficientnet_b4",
                              "efficientnet_b6"))])
    assert {"vit_tiny14", "vit_small14", "vit_large14"} <= set(list_models(kind="vit"))
    assert list_models("defm_vit_*") == ["defm_vit_l14", "defm_vit_s14"]
    vit = create_model("defm_vit_s14", depth=1)
    assert vit.embed_dim == 384 and any(k.endswith("mlp.w12.weight") for k in vit.state_dict())
    assert create_model("resnet18", width_mult=0.25).config["name"] == "resnet18"
    with pytest.raises(UnknownModelError, match="unknown model 'resnet19'.*resnet18"):
        create_model("resnet19")


HOSTILE = textwrap.dedent("""
    import json, resource, sys
    import torch
    from defm_data.models.loading import load_encoder
    from defm_data.models.exports import EncoderLoadError

    def vm_bytes():
        for line in open("/proc/self/status"):
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024

    limit = vm_bytes() + 512 * 1024 * 1024  # a few hundred MB above what the process already holds
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    out = {}
    for name in sys.argv[1:]:
        try:
            load_encoder(name)
            out[name] = "loaded"
        except EncoderLoadError as e:
            out[name] = "refused: " + str(e)
    try:  # the limit binds: one allocation of a GiB fails under it
        torch.empty(2**28, dtype=torch.float32)
        out["control"] = "allocated"
    except (MemoryError, RuntimeError):
        out["control"] = "MemoryError"
    print(json.dumps(out))
""")


def test_an_export_is_checked_against_its_weights_before_anything_is_built(tmp_path):
    torch.manual_seed(0)
    vit = create_model("vit_tiny14", embed_dim=32, depth=2, num_heads=2, img_size=28)
    good = tmp_path / "vit"
    export_encoder(good, vit, name="vit_tiny14", input_size=28)
    assert load_encoder(good).kind == "vit"
    # a 460-byte model.json asking for a ViT of 48 blocks x 16384 (hundreds of GB) beside the tiny weights
    huge = tmp_path / "huge"
    huge.mkdir()
    (huge / "model.safetensors").write_bytes((good / "model.safetensors").read_bytes())
    doc = json.loads((good / "model.json").read_text())
    doc["model"]["vit"].update(embed_dim=16384, depth=48, num_heads=16)
    (huge / "model.json").write_text(json.dumps(doc))
    # a CNN whose options ask for a wider network than any release
    cnn = tmp_path / "cnn"
    export_encoder(cnn, create_model("resnet18", width_mult=0.25), name="resnet18", input_size=64)
    doc = json.loads((cnn / "model.json").read_text())
    doc["model"]["options"]["width_mult"] = 64.0
    (cnn / "model.json").write_text(json.dumps(doc))
    # a safetensors header that claims more bytes than the file has
    lying = tmp_path / "lying"
    lying.mkdir()
    (lying / "model.json").write_text((good / "model.json").read_text())
    (lying / "model.safetensors").write_bytes((2**40).to_bytes(8, "little") + b"{}")
    res = subprocess.run([sys.executable, "-c", HOSTILE, str(huge), str(cnn), str(lying), str(good)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["control"] == "MemoryError"
    assert out[str(huge)].startswith("refused: ") and "depth 48 and width 16384" in out[str(huge)]
    assert str(huge / "model.json") in out[str(huge)] and "2 blocks of width 32" in out[str(huge)]
    assert "width_mult=64.0 is outside" in out[str(cnn)]
    assert "header claims" in out[str(lying)] and "model.safetensors" in out[str(lying)]
    assert out[str(good)] == "loaded"
    # a config that differs from its weights in one tensor's shape is refused too, naming the key
    doc = json.loads((good / "model.json").read_text())
    doc["model"]["vit"]["img_size"] = 42  # a 3x3 position grid, the weights hold 2x2
    (huge / "model.json").write_text(json.dumps(doc))
    with pytest.raises(EncoderLoadError, match=r"pos_embed: checkpoint \(1, 5, 32\) vs model \(1, 10, 32\)"):
        load_encoder(huge)
