"""Fingerprint of the project's observable behaviour, through the CLI only (so it runs unchanged across a
restructuring of the package): the demo sets' shard sha256s, and the per-step losses of a 3-step ``tiny``
pretraining and a 3-step distillation on them.

    python benchmarks/behaviour_fingerprint.py --out /tmp/fp_before > before.json
    ... change the code ...
    python benchmarks/behaviour_fingerprint.py --out /tmp/fp_after > after.json
    diff before.json after.json          # empty: same bytes, same losses
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

CLI = [sys.executable, "-m", "defm_data.cli"]
# the demo's own sets (defm_data.demo.make_sets): three regimes of 600 and a validation set of 450
SETS = {"tabletop": ("tabletop", 600, 100, "train"), "rooms": ("rooms", 600, 101, "train"),
        "outdoor": ("outdoor", 600, 102, "train"), "val": ("all", 450, 999, "val")}


def run(args: list[str]) -> None:
    env = {**os.environ, "PYTHONHASHSEED": "0", "OMP_NUM_THREADS": "1"}
    subprocess.run(CLI + args, check=True, env=env, stdout=subprocess.DEVNULL)


def losses(metrics: Path) -> list[dict]:
    rows = [json.loads(line) for line in metrics.read_text().splitlines() if line.strip()]
    return [{k: v for k, v in r.items() if "loss" in k or k == "iter"} for r in rows if "iter" in r]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    shutil.rmtree(a.out, ignore_errors=True)
    sets = a.out / "sets"
    result: dict = {"shards": {}}
    for name, (regime, count, seed, split) in SETS.items():
        d = sets / name
        run(["convert", "synthetic", "--out", str(d), "--count", str(count), "--seed", str(seed), "--regime", regime,
             "--split", split, "--samples-per-shard", "200", "--workers", "2", "--no-progress"])
        man = json.loads((d / "manifest.json").read_text())
        result["shards"][name] = {s["path"]: s["sha256"] for s in man["shards"]}
    mixture = a.out / "mix.yaml"
    mixture.write_text("seed: 0\nepoch_samples: 3000\nsources:\n" + "".join(
        f"  - {{name: {n}, path: {sets / n}, weight: {w}}}\n" for n, w in
        (("tabletop", 1.0), ("rooms", 2.0), ("outdoor", 1.0))))
    common = ["optim.iterations=3", "optim.warmup_iters=1", "train.log_every=1", "train.checkpoint_every=1000000",
              "train.knn_every=1000000"]
    run(["train", "--config", "tiny", "--data", str(mixture), "--out", str(a.out / "pretrain"), "--no-progress",
         *common])
    result["pretrain"] = losses(a.out / "pretrain" / "metrics.jsonl")
    run(["distill", "--teacher", str(a.out / "pretrain"), "--data", str(mixture), "--out", str(a.out / "distill"),
         "--students", "resnet18", *common])
    result["distill"] = losses(a.out / "distill" / "metrics.jsonl")
    json.dump(result, sys.stdout, indent=1, sort_keys=True)
    print()


if __name__ == "__main__":
    main()
