"""The tracebacks and wrong words a hostile-input probe found (README "Reliability"): each is now one line,
``error: <file>: <reason>`` from the CLI (exit 2) or the library's own error, saying what is really wrong."""
from __future__ import annotations

import os
import subprocess

import pytest
import yaml
from typer.testing import CliRunner

from _setmaker import make_set
from defm_data.cli import app
from defm_data.convert.converter import ConversionError, get_converter
from defm_data.format.limits import MAX_EPOCH_SAMPLES
from defm_data.sets.stats import StatsError, compute_stats
from defm_data.stream import MixtureError, MixtureStream
from defm_data.stream.mixture import load_mixture
from defm_data.train.batches import Batches, EmptyLoaderError

runner = CliRunner()


@pytest.fixture(scope="module")
def sets(tmp_path_factory):
    d = tmp_path_factory.mktemp("sets")
    return make_set(d / "a", "a", [4, 4]), make_set(d / "b", "b", [3])


def mixture(a, b, **top) -> dict:
    return {**top, "sources": [{"name": "a", "path": str(a), "weight": 1}, {"name": "b", "path": str(b), "weight": 2}]}


@pytest.mark.parametrize("epoch", [2**63, 10**12, MAX_EPOCH_SAMPLES + 1])
def test_an_epoch_too_large_to_schedule_is_refused_by_the_mixture(sets, epoch):
    with pytest.raises(MixtureError, match=rf"epoch_samples must be at most 1e\+11, got {epoch}"):
        MixtureStream(mixture(*sets, epoch_samples=epoch), index_cache=False)


def test_the_largest_epoch_allowed_streams_and_repeats_cannot_overflow_it(sets):
    s = MixtureStream(mixture(*sets, epoch_samples=MAX_EPOCH_SAMPLES), index_cache=False)
    assert len(s) == MAX_EPOCH_SAMPLES and next(iter(s))["key"]
    big = {"sources": [{"name": "a", "path": str(sets[0]), "repeat": MAX_EPOCH_SAMPLES}]}  # 8 × 10^11 samples
    with pytest.raises(MixtureError, match="an epoch of 800000000000 samples is more than the 1e"):
        MixtureStream(big, index_cache=False)


def test_weighted_stats_with_every_quota_zero_say_so(sets, tmp_path):
    for top in ({"epoch_samples": 0}, {}):
        m = mixture(*sets, **top)
        if not top:
            m["sources"] = [dict(s, weight=0) for s in m["sources"]] + [{"name": "r", "path": str(sets[1]),
                                                                         "repeat": 0}]
        with pytest.raises(StatsError, match="every source's quota is 0"):
            compute_stats(m, tmp_path / "st.json", mode="weighted", plot=False, progress=False)
        assert not (tmp_path / "st.json").exists()
    p = tmp_path / "zero.yaml"
    p.write_text(yaml.safe_dump(mixture(*sets, epoch_samples=0)))
    r = runner.invoke(app, ["stats", str(p), "--mode", "weighted", "--out", str(tmp_path / "o.json")])
    assert r.exit_code == 2 and "error: " in r.output and "quota is 0" in r.output and "Traceback" not in r.output


def test_an_epoch_without_one_batch_is_an_error_naming_the_numbers(sets):
    stream = MixtureStream(mixture(*sets, epoch_samples=3), index_cache=False)
    batches = Batches(stream.loader(batch_size=8, drop_last=True, collate_fn=list))
    with pytest.raises(EmptyLoaderError, match="an epoch of 3 samples gives rank 0 of 1 only 3, fewer than one "
                                               "batch of 8"):
        batches.next()
    zero = MixtureStream(mixture(*sets, epoch_samples=0), index_cache=False)
    with pytest.raises(EmptyLoaderError, match="an epoch of 0 samples"):
        Batches(zero.loader(batch_size=1, collate_fn=list)).next()


def test_a_mixture_that_cannot_be_filled_without_caps_does_not_blame_caps(sets):
    m = {"epoch_samples": 100, "sources": [{"name": "a", "path": str(sets[0]), "weight": 0},
                                           {"name": "b", "path": str(sets[1]), "repeat": 1}]}
    with pytest.raises(MixtureError) as e:
        MixtureStream(m, index_cache=False)
    assert "97 samples are left" in str(e.value) and "no source has a weight above 0" in str(e.value)
    assert "cap" not in str(e.value)
    m["sources"][0].update(weight=1, cap=5)  # with a cap, the cap is the reason
    with pytest.raises(MixtureError, match="reached its cap"):
        MixtureStream(m, index_cache=False)


def test_a_path_that_exists_is_never_said_not_to(sets, tmp_path):
    a = sets[0]
    shard = next(a.glob("*.tar"))
    dangling = tmp_path / "gone"
    dangling.symlink_to(tmp_path / "nowhere")
    for path, words in ((shard, "is a file; expected a set directory or its manifest.json"),
                        (dangling, f"is a link to {tmp_path / 'nowhere'}, which does not exist"),
                        (tmp_path / "nope", "does not exist")):
        with pytest.raises(MixtureError) as e:
            load_mixture({"sources": [{"name": "a", "path": str(path), "weight": 1}]})
        assert words in str(e.value) and (path == tmp_path / "nope") == ("does not exist" in str(e.value)
                                                                            and "link" not in str(e.value))
    with pytest.raises(ConversionError, match=f"input {dangling} is a link to .*, which does not exist"):
        get_converter("folder")(dangling)


def test_an_input_behind_a_locked_folder_is_not_said_to_be_missing(tmp_path):
    locked = tmp_path / "locked"
    (locked / "in").mkdir(parents=True)
    os.chmod(locked, 0)
    try:
        if os.access(locked / "in", os.F_OK):
            pytest.skip("running as a user that permissions do not stop")
        with pytest.raises(ConversionError, match="cannot be reached"):
            get_converter("folder")(locked / "in")
    finally:
        os.chmod(locked, 0o755)


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_stats_out_on_a_full_disk_is_one_line_and_leaves_no_partial_file(sets, tmp_path):
    mnt = tmp_path / "full"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        with open(mnt / "filler", "wb") as f:  # fill it: the first write of stats.json fails
            try:
                f.write(b"\0" * (1 << 20))
            except OSError:
                pass
        r = runner.invoke(app, ["stats", str(sets[0]), "--out", str(mnt / "stats.json")])
        assert r.exit_code == 2, r.output
        assert f"error: {mnt / 'stats.json'}: cannot write (No space left on device)" in r.output
        assert "Traceback" not in r.output and sorted(p.name for p in mnt.iterdir()) == ["filler"]
    finally:
        if subprocess.run(["umount", str(mnt)], capture_output=True).returncode:
            subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
            pytest.fail("a file in the full folder was left open")
