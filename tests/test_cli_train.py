"""`defm-data train` end to end on a tiny mixture: masks, crops, kNN monitor, export, exact resume."""
from __future__ import annotations

import json
from pathlib import Path

import torch
from typer.testing import CliRunner

from defm_data.cli import app
from defm_data.train.config import load_config
from defm_data.train.data import pretrain_loader

runner = CliRunner()
TINY = ["optim.iterations=6", "optim.warmup_iters=2", "train.batch_size_global=4", "train.log_every=1",
        "train.checkpoint_every=3", "train.knn_every=3", "crops.global_size=56", "crops.local_size=28",
        "crops.n_local=2", "dino.head_n_prototypes=64", "ibot.head_n_prototypes=64"]


def test_train_cli_runs_resumes_and_exports(tmp_path, synthetic_set):
    a, b, val = (synthetic_set(tmp_path, "a", 16, 1), synthetic_set(tmp_path, "b", 8, 2),
                 synthetic_set(tmp_path, "val", 12, 3))
    mix = tmp_path / "mix.yaml"
    mix.write_text(f"seed: 0\nepoch_samples: 24\nsources:\n  - {{name: a, path: {a}, weight: 2}}\n"
                   f"  - {{name: b, path: {b}, weight: 1}}\n")
    args = ["train", "--config", "tiny", "--data", str(mix), "--knn-train", str(a), "--knn-val", str(val),
            "--no-progress"]
    r = runner.invoke(app, args + ["--out", str(tmp_path / "run"), "--max-steps", "3", *TINY])
    assert r.exit_code == 0, (r.output, r.exception)
    r = runner.invoke(app, args + ["--out", str(tmp_path / "run"), *TINY])  # resumes at step 3
    assert r.exit_code == 0, (r.output, r.exception)
    assert "6/6 iterations" in r.output and "teacher kNN top-1" in r.output
    r2 = runner.invoke(app, args + ["--out", str(tmp_path / "straight"), *TINY])
    assert r2.exit_code == 0, (r2.output, r2.exception)

    def losses(run: Path) -> dict[int, float]:
        rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
        return {x["iter"]: x["loss"] for x in rows if "loss" in x}

    assert losses(tmp_path / "run") == losses(tmp_path / "straight")  # exact resume through the real stream
    assert list((tmp_path / "run" / "export").glob("*.safetensors"))


def test_pretrain_batches_have_masks_and_are_worker_independent(tmp_path, synthetic_set):
    a = synthetic_set(tmp_path, "a", 12, 1)
    cfg = load_config("tiny", TINY)
    batches = []
    for workers in (0, 2):
        cfg["train"]["num_workers"] = workers
        loader, _ = pretrain_loader(str(a))(cfg, 0, 1)
        batches.append(next(iter(loader)))
    b0, b2 = batches
    assert b0["global_crops"].shape == (8, 3, 56, 56) and b0["local_crops"].shape == (8, 3, 28, 28)
    assert b0["masks"].shape == (8, 16) and b0["masks"].any()
    assert b0["keys"] == b2["keys"]
    assert torch.equal(b0["global_crops"], b2["global_crops"]) and torch.equal(b0["masks"], b2["masks"])
