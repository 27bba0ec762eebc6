"""defm-data report: the numbers against the index itself, exact quantiles, the seeded grid, gaps for samples that
do not decode, skipped inputs drawn from their files, the mixture's quotas, --stats, --selection, bad input."""
from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import yaml
from hypothesis import given, settings, strategies as st
from typer.testing import CliRunner

from _setmaker import make_set
from defm_data.cli import app
from defm_data.errors import DefmError
from defm_data.format.manifest import load_manifest
from defm_data.report import gather as gather_mod
from defm_data.report.build import build_report
from defm_data.report.gather import gather
from defm_data.report.quantiles import ExactQuantiles
from defm_data.stream import MixtureStream

runner = CliRunner()


def _codes(i: int, h: int, w: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    codes = np.round(np.exp(rng.uniform(np.log(300), np.log(40000), (h, w)))).astype(np.uint16)
    codes[rng.random((h, w)) < 0.2] = 0
    return codes


@pytest.fixture(scope="module")
def sets(tmp_path_factory, synthetic_set) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("report-sets")
    return {"synth": synthetic_set(d, "synth", 40, 5),
            "codes": make_set(d / "codes", "codes", [30, 25, 20], h=12, w=16, codes_fn=_codes),
            "small": make_set(d / "small", "small", [7], h=6, w=8)}


@pytest.fixture(scope="module")
def mixture(sets, tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("report-mix") / "mix.yaml"
    p.write_text(yaml.safe_dump({"seed": 3, "epoch_samples": 200, "sources": [
        {"name": "synth", "path": str(sets["synth"]), "weight": 1.0},
        {"name": "codes", "path": str(sets["codes"]), "weight": 3.0, "cap": 120},
        {"name": "small", "path": str(sets["small"]), "repeat": 2.0}]}))
    return p


def _fields(html: str, name: str, source: str | None = None) -> list[str]:
    src = f' data-source="{source}"' if source else "[^>]*"
    return re.findall(rf'<td data-field="{re.escape(name)}"{src}>([^<]*)<', html)


# ------------------------------------------------------------------------------------------------- quantiles

@settings(max_examples=60, deadline=None)
@given(st.lists(st.one_of(st.floats(-1e6, 1e6, width=32), st.sampled_from([0.0, -0.0, 1.5, float("nan")])),
                min_size=1, max_size=300),
       st.lists(st.floats(0, 1), min_size=1, max_size=5), st.integers(1, 7))
def test_exact_quantiles_equal_numpy_in_any_batching(values, qs, parts):
    v = np.asarray(values, np.float32)
    q = ExactQuantiles(qs)
    chunks = np.array_split(v, parts)
    for c in chunks:
        q.add(c)
    q.start_second_pass()
    for c in chunks:
        q.add_second(c)
    finite = v[~np.isnan(v)].astype(np.float64)
    if not finite.size:
        assert all(np.isnan(x) for x in q.result())
        return
    assert q.result() == [float(x) for x in np.quantile(finite, qs)]
    assert (q.min, q.max, q.n) == (finite.min(), finite.max(), finite.size)


# ------------------------------------------------------------------------------------------------- numbers

def test_gathered_numbers_are_the_index_s_in_any_batch_size(mixture, sets, monkeypatch):
    whole = gather(mixture, choose=16, seed=1)
    monkeypatch.setattr(gather_mod, "_BATCH_ROWS", 7)
    batched = gather(mixture, choose=16, seed=1)
    for f, g in zip(whole.sources, batched.sources):
        assert f.quantiles == g.quantiles and f.resolutions == g.resolutions
        assert [r.key for r in f.chosen] == [r.key for r in g.chosen]
        assert all((f.depth_hist[c] == g.depth_hist[c]).all() for c in f.depth_hist)
    codes = whole.sources[1]
    t = pq.read_table(sets["codes"] / "index.parquet")
    for c in ("valid_fraction", "depth_min", "depth_median", "depth_max"):
        want = np.quantile(np.asarray(t[c], np.float64), gather_mod.QUANTILES).tolist()
        assert codes.quantiles[c] == want
    assert codes.num_samples == codes.index_rows == 75 and codes.num_shards == 3
    assert codes.resolutions == {(16, 12): 75}
    assert int(codes.depth_hist["depth_median"].sum()) + sum(codes.depth_out_of_range["depth_median"]) == 75
    assert int(codes.vf_hist.sum()) == 75
    # the quotas are the stream's own plan
    stream = MixtureStream(str(mixture), index_cache=False)
    assert [f.quota for f in whole.sources] == stream.quotas and whole.epoch_samples == stream.epoch_samples


def test_the_seeded_choice_depends_on_the_seed_only(mixture):
    a = [r.key for r in gather(mixture, choose=5, seed=0).sources[0].chosen]
    b = [r.key for r in gather(mixture, choose=5, seed=0).sources[0].chosen]
    c = [r.key for r in gather(mixture, choose=5, seed=9).sources[0].chosen]
    assert a == b and a != c and len(set(a)) == 5


# ------------------------------------------------------------------------------------------------- the page

def test_report_of_a_mixture(mixture, sets, tmp_path):
    out = tmp_path / "r.html"
    r = runner.invoke(app, ["report", str(mixture), "--out", str(out), "--samples", "4", "--no-progress"])
    assert r.exit_code == 0, r.output
    html = out.read_text()
    manifests = {k: load_manifest(v) for k, v in sets.items()}
    assert _fields(html, "num_samples") == [f"{sum(m['num_samples'] for m in manifests.values()):,}"]
    for name, m in manifests.items():
        assert _fields(html, "samples", name) == [f"{m['num_samples']:,}"]
        assert _fields(html, "shards", name) == [str(len(m["shards"]))]
    stream = MixtureStream(str(mixture), index_cache=False)
    assert [int(x.replace(",", "")) for x in _fields(html, "quota")] == stream.quotas
    assert html.count('<figure data-key=') == 12  # 4 per source
    assert "http://" not in html.replace('xmlns="http://www.w3.org/2000/svg"', "") and "<script" not in html
    assert "synth" in html and "intrinsics" in html and "fx 45.7" in html  # the synthetic camera, from records
    assert "Problems found" not in html
    # the same inputs and seed give the same page
    again = tmp_path / "again.html"
    build_report(mixture, again, samples=4, progress=False)
    assert again.read_bytes() == out.read_bytes()


def test_a_sample_that_does_not_decode_is_a_counted_gap(tmp_path):
    bad = {3: {"depth.zst": b"not zstd at all"}}
    d = make_set(tmp_path / "bad", "bad", [6], extra_members=bad)
    s = build_report(d, tmp_path / "r.html", samples=6, progress=False)
    html = (tmp_path / "r.html").read_text()
    assert s.undecodable == 1 and html.count('class="failed"') == 1
    assert "does not decode: corrupt_sample" in html and "(1 of 6 do not decode)" in html
    assert "Problems found" in html and "1 of the 6 drawn samples do not decode" in html


def test_skipped_inputs_are_drawn_from_their_files(tmp_path):
    root = tmp_path / "in"
    root.mkdir()
    cv2.imwrite(str(root / "a.png"), np.full((4, 4), 1500, np.uint16))
    big = np.full((8, 8), 2500, np.uint16)
    big[:2] = 0
    cv2.imwrite(str(root / "big.png"), big)
    (root / "text.png").write_text("not a png")
    out = tmp_path / "set"
    r = runner.invoke(app, ["convert", "folder", str(root), "--out", str(out), "--scale", "0.001", "--max-pixels", "20",
                            "--no-progress"])
    assert r.exit_code == 0, r.output
    s = build_report(out, tmp_path / "r.html", progress=False)
    html = (tmp_path / "r.html").read_text()
    assert s.grid == 1
    m = load_manifest(out)
    assert set(m["skipped"]) >= {"too_many_pixels"}
    assert 'alt="input big.png"' in html and "raw values 2500–2500" in html
    assert "not readable" in html or "unreadable" in html  # text.png: skipped, and not drawable either


def test_stats_section(mixture, tmp_path):
    from defm_data.sets.stats import compute_stats

    st = compute_stats(mixture, tmp_path / "stats.json", plot=False, progress=False)
    build_report(mixture, tmp_path / "r.html", stats=tmp_path / "stats.json", samples=1, progress=False)
    html = (tmp_path / "r.html").read_text()
    assert 'id="stats"' in html and f"{st['mean'][0]:.5g}" in html
    assert "depth of every valid pixel" in html


# ------------------------------------------------------------------------------------------------- selection

@pytest.fixture(scope="module")
def curated(tmp_path_factory) -> dict:
    """Sets with duplicates, leaks and flat frames (tests/_curate_data.scene_mixture), embedded and curated by the
    real ``embed`` and ``curate``."""
    from _curate_data import scene_mixture
    from defm_data.curate.config import CurateConfig
    from defm_data.curate.run import run_curate
    from defm_data.eval.embed_store import embed_mixture

    root = tmp_path_factory.mktemp("report-curated")
    info = scene_mixture(root / "sets")
    (root / "mix.yaml").write_text(yaml.safe_dump(info["mixture"]))
    stored = {"sources": info["mixture"]["sources"] + [{"name": "val", "path": str(info["val"]), "weight": 1.0}]}
    embed_mixture(stored, "thumbnail", root / "emb", progress=False)
    meta, _ = run_curate(str(root / "mix.yaml"), str(root / "emb"), root / "sel",
                         CurateConfig(dedup_eps=0.01, target_count=40), against=[str(info["val"])], progress=False)
    return {**info, "root": root, "meta": meta}


def _section(html: str, anchor: str) -> str:
    start = html.index(f'id="{anchor}"')
    end = html.find("<h3", start + 1)
    return html[start:end if end > 0 else len(html)]


def test_selection_section_of_a_real_selection(curated, monkeypatch):
    from defm_data.curate import picks

    root, meta = curated["root"], curated["meta"]
    monkeypatch.setattr(gather_mod, "_BATCH_ROWS", 7)  # index keys in batches that do not line up with anything
    build_report(root / "mix.yaml", root / "r.html", selection=root / "sel", samples=1, progress=False)
    html = (root / "r.html").read_text()
    for reason, n in meta["counts"]["by_reason"].items():
        assert _fields(html, f"selection.{reason}") == [f"{n:,}"]
    for src, slot in meta["counts"]["by_source"].items():
        assert _fields(html, f"selection.{src}.total") == [f"{slot['total']:,}"]
        assert _fields(html, f"selection.{src}.kept") == [f"{slot['kept']:,}"]
        for reason, n in slot["dropped"].items():
            assert _fields(html, f"selection.{src}.{reason}") == [f"{n:,}"]
    assert 'class="warn"' not in _section(html, "selection")  # every set in the selection, counts agree
    rows = pq.read_table(root / "sel" / "selection.parquet")
    # the removed duplicates shown are the ones curate's pictures choose (curate.picks, in one batch here)
    dup = rows.filter(pc.equal(rows["reason"], "semantic_duplicate"))
    chooser = picks.DuplicatePairs(seed=0)
    chooser.offer(dup["key"], dup["similarity"].to_numpy(), lambda idx: dup["key"].take(idx).to_pylist())
    shown = _section(html, "selection-duplicates")
    assert len(chooser.chosen) == 12 and all(f'<span class="key">{k}</span>' in shown for k in chooser.chosen)
    assert "not in this report" not in shown and shown.count("<figcaption>its kept twin") == 12
    # galleries: the largest level-1 clusters, their sizes and kept counts from the rows themselves
    t = rows.select(["cluster_l1", "keep"]).to_pylist()
    sizes = Counter(r["cluster_l1"] for r in t if r["cluster_l1"] is not None)
    kept = Counter(r["cluster_l1"] for r in t if r["keep"])
    top = sorted(sizes, key=lambda c: (-sizes[c], c))[:picks.CLUSTERS]
    got = re.findall(r"<h4>cluster (\d+): (\d+) samples, (\d+) kept</h4>", html)
    assert [(int(c), int(n), int(k)) for c, n, k in got] == [(c, sizes[c], kept[c]) for c in top]
    # examples of the other reasons, a leak beside the evaluation frame it matches (not a set of this report)
    assert "dropped for <span class=\"mono\">eval_leak</span>" in html and "its match (v)" in html
    assert "dropped for <span class=\"mono\">zero_embedding</span>" in html


def test_a_selection_of_other_sets_is_noted_or_refused(curated, sets, tmp_path):
    root = curated["root"]
    sel = root / "sel"
    # one set of the selection's mixture: its rows, and a note that the selection holds more
    build_report(root / "sets" / "b", tmp_path / "one.html", selection=sel, samples=0, records=0, progress=False)
    html = (tmp_path / "one.html").read_text()
    beta = curated["meta"]["counts"]["by_source"]["beta"]
    assert _fields(html, "selection.b.kept") == [f"{beta['kept']:,}"]
    assert "the selection holds 55 more rows, of sets this report does not show (of source alpha)" in html
    # a set the selection was not made for: a note, the others still counted
    (tmp_path / "more.yaml").write_text(yaml.safe_dump({"sources": curated["mixture"]["sources"] + [
        {"name": "small", "path": str(sets["small"]), "weight": 1.0}]}))
    build_report(tmp_path / "more.yaml", tmp_path / "more.html", selection=sel, samples=0, records=0, progress=False)
    assert f"{sets['small']}: not in this selection" in (tmp_path / "more.html").read_text()
    r = runner.invoke(app, ["report", str(sets["small"]), "--selection", str(sel), "--out", str(tmp_path / "r.html"),
                            "--no-progress"])
    assert r.exit_code == 2 and "was made for other inputs" in r.output, r.output
    # an edited selection fails the reader's checks: a one-line error, as in every other consumer
    t = pq.read_table(sel / "selection.parquet")
    for name, table, match in [("intkeep", t.set_column(2, "keep", pa.array([1] * t.num_rows)), "'keep' is int64"),
                               ("swapped", pa.concat_tables([t.slice(1, 1), t.slice(0, 1), t.slice(2)]), "has key")]:
        bad = tmp_path / name
        bad.mkdir()
        pq.write_table(table, bad / "selection.parquet")
        m = json.loads((sel / "selection.json").read_text())
        m["parquet_bytes"] = (bad / "selection.parquet").stat().st_size
        (bad / "selection.json").write_text(json.dumps(m))
        r = runner.invoke(app, ["report", str(root / "mix.yaml"), "--selection", str(bad), "--out",
                                str(tmp_path / "r.html"), "--no-progress"])
        assert r.exit_code == 2 and match in r.output and len(r.output.strip().splitlines()) == 1, r.output


# ------------------------------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("case", ["missing_set", "not_a_set", "bad_stats", "bad_selection", "out_is_a_manifest",
                                  "out_is_a_folder", "index_too_long"])
def test_bad_input_is_one_line(case, sets, tmp_path):
    target, extra = str(sets["small"]), []
    out = tmp_path / "r.html"
    if case == "missing_set":
        target = str(tmp_path / "nope")
    elif case == "not_a_set":
        (tmp_path / "empty").mkdir()
        target = str(tmp_path / "empty")
    elif case == "bad_stats":
        (tmp_path / "s.json").write_text('{"format": "something else"}')
        extra = ["--stats", str(tmp_path / "s.json")]
    elif case == "bad_selection":
        (tmp_path / "sel").mkdir()
        pq.write_table(pa.table({"x": [1]}), tmp_path / "sel" / "selection.parquet")
        (tmp_path / "sel" / "selection.json").write_text('{"format": "defm-selection"}')
        extra = ["--selection", str(tmp_path / "sel")]
    elif case == "out_is_a_manifest":
        out = sets["small"] / "manifest.json"
    elif case == "out_is_a_folder":
        out = tmp_path
    elif case == "index_too_long":
        d = make_set(tmp_path / "long", "long", [3])
        t = pq.read_table(d / "index.parquet")
        pq.write_table(pa.concat_tables([t, t]), d / "index.parquet")
        target = str(d)
    before = (sets["small"] / "manifest.json").read_bytes()
    r = runner.invoke(app, ["report", target, "--out", str(out), "--no-progress", *extra])
    assert r.exit_code == 2, r.output
    assert r.output.startswith("error: ") and len(r.output.strip().splitlines()) == 1, r.output
    assert (sets["small"] / "manifest.json").read_bytes() == before
    assert not (tmp_path / "r.html").exists()


def test_report_error_is_a_defm_error():
    assert issubclass(gather_mod.ReportError, DefmError)


def test_a_range_image_tile_is_folded_into_strips_not_drawn_8_pixels_tall():
    from defm_data.report.grid import tile_image

    scan = np.random.default_rng(0).uniform(2.0, 60.0, (64, 2048)).astype(np.float32)
    meta = {"depth_type": "range", "intrinsics": None,
            "projection": {"model": "spherical", "rows": 64, "cols": 2048, "fov_up_deg": 3.0, "fov_down_deg": -25.0}}
    assert tile_image(scan, 2.0, 60.0).shape[:2] == (8, 256)  # as a pinhole frame would be drawn
    h, w = tile_image(scan, 2.0, 60.0, meta).shape[:2]
    assert w == 256 and h > 100
