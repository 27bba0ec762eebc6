"""The model-side CLI end to end on tiny random models and a small synthetic set."""
from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from defm_data.cli import app

runner = CliRunner()


def _run(*args: str, code: int = 0) -> str:
    r = runner.invoke(app, [str(a) for a in args])
    assert r.exit_code == code, (r.exit_code, r.output, r.exception)
    return r.output


@pytest.fixture(scope="module")
def sets(tmp_path_factory, synthetic_set):
    root = tmp_path_factory.mktemp("sets")
    return {name: synthetic_set(root, name, n, seed) for name, seed, n in (("train", 1, 36), ("val", 2, 18))}


def test_eval_knn_linear_seg_and_json(sets, tmp_path):
    common = ["--model", "vit_tiny14", "--train", sets["train"], "--val", sets["val"], "--size", "56",
              "--cache-dir", tmp_path / "cache"]
    out = _run("eval", "knn", *common, "--json", tmp_path / "knn.json")
    res = json.loads((tmp_path / "knn.json").read_text())
    assert 0 <= res["top1"] <= res["top5"] <= 100 and "top1" in out
    assert "top1" in _run("eval", "linear", *common, "--epochs", "5")
    assert "miou" in _run("eval", "seg", *common, "--epochs", "2")
    assert "error" in _run("eval", "knn", "--model", "no_such_model", "--train", sets["train"], "--val",
                           sets["val"], code=2)


def test_embed_and_pca(sets, tmp_path):
    out = _run("embed", sets["val"], "--model", "resnet18", "--out", tmp_path / "f.npy", "--size", "64")
    assert "18 ×" in out
    feats = np.load(tmp_path / "f.npy")
    assert feats.shape[0] == 18 and np.isfinite(feats).all()
    out = _run("pca", "--model", "vit_tiny14", "--images", sets["val"], "--out", tmp_path / "pca.png",
               "--count", "4", "--size", "56")
    assert (tmp_path / "pca.png").exists() and "4 images" in out


def test_bench_models_runs_on_cpu():
    out = _run("bench", "models", "--models", "resnet18", "--batch-sizes", "1", "--image-size", "64",
               "--repeats", "1", "--width-mult", "0.25")
    assert "resnet18" in out
