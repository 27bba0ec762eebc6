"""Every failure a user can cause is one line, ``error: <file>: <reason>``, exit 2 (the real CLI, in a real
process where signals and locks are the point); Ctrl-C says how to resume; one writer per set."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from defm_data.cli import app
from defm_data.sets.verify import verify_set

runner = CliRunner()
CMD = [sys.executable, "-m", "defm_data.cli"]
SLOW = ["convert", "synthetic", "--count", "400", "--seed", "5", "--width", "64", "--height", "48",
        "--samples-per-shard", "8", "--no-progress"]


def run(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    """The CLI in a process of its own (where signals, locks and the exit status are real)."""
    return subprocess.run(CMD + [str(a) for a in args], capture_output=True, text=True, timeout=600,
                          env={**os.environ, **(env or {})})


def invoke(*args: str) -> subprocess.CompletedProcess:
    """The same CLI in this process (much faster to start), shaped like :func:`run`'s result."""
    r = runner.invoke(app, [str(a) for a in args])
    return subprocess.CompletedProcess(args, r.exit_code, r.stdout, r.stderr)


def one_error_line(r: subprocess.CompletedProcess, *fragments: str) -> str:
    """The run failed with exit 2 and exactly one line on stderr, ``error: ...``, holding ``fragments``."""
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for f in fragments:
        assert f in lines[0], (f, lines[0])
    return lines[0]


def units_done(out: Path) -> int:
    return len(list((out / "units").glob("unit-*.json"))) if (out / "units").is_dir() else 0


def wait_for_units(proc: subprocess.Popen, out: Path, n: int) -> None:
    deadline = time.time() + 120
    while units_done(out) < n and time.time() < deadline and proc.poll() is None:
        time.sleep(0.01)
    assert proc.poll() is None, "the conversion finished too early; make it longer"


@pytest.fixture(scope="module")
def small_set(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sets") / "s"
    r = invoke("convert", "synthetic", "--out", out, "--count", "12", "--width", "48", "--height", "40",
               "--no-progress")
    assert r.returncode == 0, r.stderr
    return out


def test_user_errors_are_one_line_and_exit_2(tmp_path, small_set):
    (tmp_path / "afile").write_text("x")
    one_error_line(invoke("convert", "synthetic", "--out", tmp_path / "afile" / "set", "--count", "2",
                          "--no-progress"), "afile/set: cannot create the folder")
    one_error_line(invoke("shard", tmp_path / "nothing", "--out", tmp_path / "m"), "nothing: neither a set")
    part = tmp_path / "part" / "units"
    part.mkdir(parents=True)
    (part / "unit-000000.json").write_text("{")
    one_error_line(invoke("shard", tmp_path / "part", "--out", tmp_path / "m"), "unit-000000.json: unreadable")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text('{"format": "defm-depth-shards", "shards": [{"path": 3}]}')
    for cmd in (["inspect", bad], ["stream", bad], ["shard", bad, "--out", tmp_path / "m"],
                ["stats", bad, "--out", tmp_path / "st.json", "--no-progress"]):
        one_error_line(invoke(*cmd), "bad/manifest.json: shards[0] has no usable 'path'")
    one_error_line(invoke("stream", tmp_path / "none.yaml"), "none.yaml")
    one_error_line(invoke("eval", "knn", "--model", "resnet18", "--train", "/nonexistent", "--val", small_set,
                       "--limit", "2"), "/nonexistent: no manifest.json")
    one_error_line(invoke("shard", small_set, "--out", small_set), "is the input")
    assert verify_set(small_set).ok


def test_a_refused_checkpoint_is_one_line_for_train_and_distill(tmp_path, small_set):
    class Payload:  # what a hostile checkpoint would run if it were unpickled
        def __reduce__(self):
            return (print, ("PWNED",))

    ckpt = tmp_path / "run" / "checkpoints" / "ckpt-00000005"
    ckpt.mkdir(parents=True)
    torch.save({"model": Payload()}, ckpt / "train.pt")
    (tmp_path / "run" / "checkpoints" / "latest").write_text("ckpt-00000005\n")
    r = invoke("train", "--config", "tiny", "--data", small_set, "--out", tmp_path / "run", "optim.iterations=2",
            "optim.warmup_iters=1")
    line = one_error_line(r, "train.pt: refused: not a plain weights-only checkpoint")
    assert "PWNED" not in r.stdout + r.stderr and "add_safe_globals" not in line
    r = invoke("distill", "--teacher", tmp_path / "run", "--data", small_set, "--out", tmp_path / "d")
    one_error_line(r, "train.pt: refused")
    assert "PWNED" not in r.stdout + r.stderr


def test_debug_shows_the_traceback(tmp_path):
    args = ["shard", tmp_path / "nothing", "--out", tmp_path / "m"]
    assert "Traceback" not in run(*args).stderr
    for r in (run("--debug", *args), run(*args, env={"DEFM_DEBUG": "1"})):
        assert r.returncode == 2 and "Traceback" in r.stderr and "SetOpError" in r.stderr
        assert r.stderr.rstrip().splitlines()[-1].startswith("error: ")


def test_a_second_conversion_into_one_folder_is_refused_naming_the_holder(tmp_path):
    out = tmp_path / "set"
    long = SLOW[:3] + ["4000"] + SLOW[4:] + ["--out", str(out)]
    first = subprocess.Popen(CMD + long, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_units(first, out, 1)
        one_error_line(run(*long[:-2], "--out", out), f"{out}: process {first.pid} is writing this set")
        # a --part run over units the first one writes is refused too
        one_error_line(run(*long, "--part", "1/2"), f"process {first.pid}")
    finally:
        first.kill()  # a holder that dies (kill -9) leaves no stale lock behind
        first.wait()
    before = units_done(out)
    second = subprocess.Popen(CMD + long, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        wait_for_units(second, out, before + 1)  # it took the lock and carries on where the first stopped
    finally:
        second.kill()
        _, err = second.communicate()
    assert "error" not in err


@pytest.mark.parametrize("workers", [1, 2])
def test_ctrl_c_says_how_to_resume_and_the_rerun_completes_identically(tmp_path, workers):
    out, ref = tmp_path / "set", tmp_path / "ref"
    args = SLOW[:3] + ["160"] + SLOW[4:] + ["--workers", str(workers)]
    proc = subprocess.Popen(CMD + args + ["--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    wait_for_units(proc, out, 2)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, (stdout, stderr)
    assert stderr.strip().splitlines()[-1] == "interrupted; rerun the same command to resume"
    assert "Traceback" not in stderr
    r = run(*args, "--out", out)
    assert r.returncode == 0 and "already done" in r.stdout, r.stderr
    assert run(*args, "--out", ref).returncode == 0
    shards = sorted(p.name for p in out.glob("*.tar"))
    assert shards == sorted(p.name for p in ref.glob("*.tar"))
    assert all((out / n).read_bytes() == (ref / n).read_bytes() for n in shards)
    assert not list(out.glob(".*.tmp")) and verify_set(out).ok


def test_a_hint_never_repeats_the_option_given_and_names_the_file_once(tmp_path, realdata):
    scene = tmp_path / "nyu" / "bedroom_0001"
    scene.mkdir(parents=True)
    (scene / "d-1.0-1.pgm").write_bytes((realdata / "open3d_rgbd" / "other_formats" / "NYU_depth.pgm").read_bytes())
    r = runner.invoke(app, ["convert", "nyu", str(tmp_path / "nyu"), "--out", str(tmp_path / "o"),
                            "--pgm-byteorder", "big", "--no-progress"])
    line = next(ln for ln in r.output.splitlines() if ln.startswith("skipped not_kinect_disparity"))
    assert "try --pgm-byteorder" not in line and "leave out --pgm-byteorder big" in line
    assert line.count("d-1.0-1.pgm") == 1
