"""The demo's output folder: the demo overwrites and deletes in it, so it must be the demo's own."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from defm_data.demo import DemoOutputError, claim_output


def _demo_like(d: Path) -> None:
    (d / "sets" / "tabletop").mkdir(parents=True)
    (d / "sets" / "tabletop" / "manifest.json").write_text("{}")
    (d / "pretrain").mkdir()
    (d / "stats.json").write_text("{}")


def test_a_new_or_empty_folder_is_claimed(tmp_path):
    claim_output(tmp_path / "new" / "out", fresh=True)
    assert (tmp_path / "new" / "out").is_dir()
    (tmp_path / "empty").mkdir()
    claim_output(tmp_path / "empty", fresh=False)


def test_an_earlier_demo_output_is_reused_or_emptied(tmp_path):
    _demo_like(tmp_path)
    claim_output(tmp_path, fresh=False)
    assert (tmp_path / "stats.json").exists()
    claim_output(tmp_path, fresh=True)
    assert tmp_path.is_dir() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fresh", [False, True])
def test_a_folder_with_files_of_someone_else_is_refused_untouched(tmp_path, fresh):
    _demo_like(tmp_path)
    (tmp_path / "thesis.tex").write_text("mine")
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    with pytest.raises(DemoOutputError, match="thesis.tex, which the demo does not write"):
        claim_output(tmp_path, fresh=fresh)
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def test_a_link_or_a_file_is_refused(tmp_path):
    (tmp_path / "target").mkdir()
    (tmp_path / "target" / "keep.txt").write_text("keep")
    os.symlink(tmp_path / "target", tmp_path / "link")
    with pytest.raises(DemoOutputError, match="is a link or a file"):
        claim_output(tmp_path / "link", fresh=True)
    assert (tmp_path / "target" / "keep.txt").read_text() == "keep"
    (tmp_path / "f").write_text("x")
    with pytest.raises(DemoOutputError, match="is a link or a file"):
        claim_output(tmp_path / "f", fresh=True)


def test_a_linked_entry_is_unlinked_not_followed(tmp_path):
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "keep.txt").write_text("keep")
    out = tmp_path / "out"
    out.mkdir()
    os.symlink(tmp_path / "elsewhere", out / "sets")  # a name the demo writes, but a link to someone's folder
    claim_output(out, fresh=True)
    assert not (out / "sets").exists() and (tmp_path / "elsewhere" / "keep.txt").read_text() == "keep"
