"""Every file a command reads is bounded before it is parsed: its size, how deeply it nests, how far its YAML
aliases expand, and how much of a value an error message quotes; numbers that size something are range-checked.

Each case is one a hostile or careless user tried (README "Reliability", "Sizes and depths before parsing"); each
ends in the reader's own one-line error naming the file, never a ``MemoryError``, ``RecursionError`` or a hang.
"""
from __future__ import annotations

import json
import struct
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from _setmaker import make_set
from defm_data.cli import app
from defm_data.convert.sources.common import SideFileError, read_mapping_file
from defm_data.format.bounded import ParseError, parse_json, parse_yaml, short_repr
from defm_data.format.limits import MAX_CONFIG_BYTES, MAX_NESTING, MAX_YAML_NODES
from defm_data.format.manifest import INDEX_NAME, INDEX_SCHEMA, MANIFEST_NAME, ManifestError, load_manifest
from defm_data.models.exports import EncoderLoadError, export_encoder
from defm_data.models.loading import load_encoder
from defm_data.models.registry import create_model
from defm_data.models.weights import WeightsError, safetensors_shapes
from defm_data.sets.inspect_set import summary_lines
from defm_data.sets.verify import verify_set
from defm_data.storage import StorageError, options as storage_options
from defm_data.storage.redact import add_secrets_from
from defm_data.stream.mixture import MixtureError, load_mixture
from defm_data.train.config import ConfigError, load_config

DEEP = 100_000


def laughs(levels: int, width: int = 9) -> str:
    """A YAML "billion laughs": anchors ``b0..b{levels-1}``, ``b{i}`` a list of ``width`` aliases of ``b{i-1}``
    (``width ** levels`` strings once expanded, a few hundred bytes on disk), under a ``description`` key."""
    lines = [f"  b0: &b0 [{', '.join(['lol'] * width)}]"]
    lines += [f"  b{i}: &b{i} [{', '.join([f'*b{i - 1}'] * width)}]" for i in range(1, levels)]
    return "description:\n" + "\n".join(lines) + "\n"


def sparse_file(path: Path, size: int) -> Path:
    """A file of ``size`` bytes that takes no disk space (a reader that reads it first would see zeros)."""
    with open(path, "wb") as f:
        f.truncate(size)
    return path


@pytest.fixture
def set_dir(tmp_path):
    return make_set(tmp_path / "a", "a", [3, 2])


# ------------------------------------------------------------------------------------------------ mixtures

def mixture_pointing(field: str, alias: str, set_dir: Path) -> str:
    """A one-source mixture whose ``field`` is the YAML alias ``alias``."""
    source = {"name": "a", "path": str(set_dir), "weight": 1, field: alias}
    return (f"seed: {alias if field == 'seed' else 0}\nsources:\n  - {{"
            + ", ".join(f"{k}: {v}" for k, v in source.items() if k != "seed") + "}\n")


@pytest.mark.parametrize("field", ["seed", "weight", "path", "cap"])
def test_an_alias_bomb_in_a_mixture_field_is_refused_before_it_is_expanded(tmp_path, set_dir, field):
    p = tmp_path / "bomb.yaml"
    p.write_text(laughs(10) + mixture_pointing(field, "*b9", set_dir))  # 9^10 = 3.5 billion strings
    with pytest.raises(MixtureError, match=f"{p}: refused, more than {MAX_YAML_NODES} values once its aliases"):
        load_mixture(p)


@pytest.mark.parametrize("field", ["seed", "weight", "path"])
def test_a_large_value_in_a_mixture_field_is_quoted_short_on_one_line(tmp_path, set_dir, field):
    p = tmp_path / "wide.yaml"
    # 8^6 = 262 144 strings: inside the expansion limit, still a huge repr
    p.write_text(laughs(6, width=8) + mixture_pointing(field, "*b5", set_dir))
    with pytest.raises(MixtureError) as e:
        load_mixture(p)
    msg = str(e.value)
    assert "\n" not in msg and len(msg) < 400 and str(p) in msg and "[[" in msg and "..." in msg


def test_an_alias_bomb_in_storage_options_is_refused_without_walking_it(tmp_path):
    p = tmp_path / "so.yaml"
    p.write_text(laughs(6, width=8) + "sources:\n  - {name: a, path: s3://bkt/a, weight: 1, "
                 "storage_options: {client_kwargs: *b5}}\n")
    with pytest.raises(MixtureError, match="storage_options: more than 10000 values"):
        load_mixture(p)
    # the same from Python: 9^12 paths through 12 shared mappings, every key secret-named
    bomb: dict = {"secret": "s3cr3t-value"}
    for _ in range(12):
        bomb = {f"token_{i}": bomb for i in range(9)}
    with pytest.raises(StorageError, match="more than 10000 values"):
        storage_options.register("s3://bkt/x", {"config_kwargs": bomb})
    with pytest.raises(MixtureError, match="more than 10000 values"):
        load_mixture({"sources": [{"name": "a", "path": "s3://bkt/a", "weight": 1}]}, storage_options=bomb)
    add_secrets_from(bomb)  # the walk itself visits each mapping once: 13 visits, not 9^12


def test_a_mixture_file_over_the_limit_is_refused_unread(tmp_path):
    p = sparse_file(tmp_path / "huge.yaml", 100 << 20)
    with pytest.raises(MixtureError, match=f"{p}: 104857600 bytes, over the {MAX_CONFIG_BYTES}-byte limit"):
        load_mixture(p)


def test_deep_or_recursive_yaml_is_refused_without_recursion_error(tmp_path):
    with pytest.raises(ParseError, match="nested deeper than"):
        parse_yaml("[" * 20_000 + "]" * 20_000, "deep.yaml")  # past Python's recursion limit
    with pytest.raises(ParseError, match=f"nested deeper than {MAX_NESTING}"):
        parse_yaml("[" * (MAX_NESTING + 1) + "]" * (MAX_NESTING + 1), "deep.yaml")
    with pytest.raises(ParseError, match="alias refers to the collection that contains it"):
        parse_yaml("a: &a [1, *a]", "loop.yaml")
    with pytest.raises(ParseError, match="not valid YAML"):
        parse_yaml("seed: " + "9" * 10_000, "digits.yaml")  # past Python's int-conversion limit
    assert parse_yaml("a: &x {k: 1}\nb: *x\n", "ok.yaml") == {"a": {"k": 1}, "b": {"k": 1}}  # anchors still work


def test_short_repr_is_bounded_whatever_the_value():
    wide: list = ["lol"] * 9
    for _ in range(12):
        wide = [wide] * 9  # 9^13 strings by reference
    for v in (wide, "x" * 10**7, 10**4000, {"a": wide}, b"\x00" * 10**6):
        text = short_repr(v)
        assert len(text) <= 80 and "\n" not in text


# ------------------------------------------------------------------------------------------------ sets

def test_a_manifest_over_its_limit_is_refused_unread(set_dir, monkeypatch):
    sparse_file(set_dir / MANIFEST_NAME, 200 << 20)
    with pytest.raises(ManifestError, match=r"209715200 bytes, over the 67108864-byte limit .*DEFM_MAX_MANIFEST"):
        load_manifest(set_dir)
    monkeypatch.setenv("DEFM_MAX_MANIFEST_BYTES", "100")  # and the limit is the user's to move
    (set_dir / MANIFEST_NAME).write_text(json.dumps({"format": "x", "pad": "y" * 200}))
    with pytest.raises(ManifestError, match="over the 100-byte limit"):
        load_manifest(set_dir)


@pytest.mark.parametrize("depth", [MAX_NESTING + 1, DEEP])
def test_a_deeply_nested_manifest_is_refused(set_dir, depth):
    m = json.loads((set_dir / MANIFEST_NAME).read_text())
    text = json.dumps(m)[:-1] + ', "options": ' + "[" * depth + "]" * depth + "}"
    (set_dir / MANIFEST_NAME).write_text(text)
    with pytest.raises(ManifestError, match="nested deeper than"):
        load_manifest(set_dir)
    rep = verify_set(set_dir)
    assert not rep.ok and any("nested deeper" in p for p in rep.problems)


def test_an_index_whose_footer_claims_millions_of_rows_is_refused_from_the_footer(set_dir):
    n = 5_000_000  # a small file of nulls that would take gigabytes to read (the probe's claimed 5·10^7: 15 GB)
    pq.write_table(pa.table({f.name: pa.nulls(n, f.type) for f in INDEX_SCHEMA}, schema=INDEX_SCHEMA),
                   set_dir / INDEX_NAME)
    assert (set_dir / INDEX_NAME).stat().st_size < 1 << 20
    with pytest.raises(ManifestError, match=f"{n} rows, more than the 5 samples of its set"):
        summary_lines(set_dir)
    rep = verify_set(set_dir)
    assert not rep.ok and any(f"{n} rows" in p for p in rep.problems)
    emb = set_dir.parent / "emb"  # embed reads the shards, not the index
    assert CliRunner().invoke(app, ["embed", str(set_dir), "--model", "thumbnail", "--out", str(emb)]).exit_code == 0
    for args in (["report", str(set_dir), "--out", str(set_dir.parent / "r.html")],
                 ["curate", str(set_dir), "--embeddings", str(emb), "--out", str(set_dir.parent / "sel")]):
        r = CliRunner().invoke(app, args)  # the report and curate's alignment open the index as the format does
        assert r.exit_code == 2 and f"{n} rows, more than the 5 samples of its set" in r.output, (args, r.output)


def test_an_index_whose_footer_claims_huge_columns_is_refused(set_dir, monkeypatch):
    from defm_data.format import manifest as mf

    monkeypatch.setattr(mf, "MAX_INDEX_ROW_BYTES", 8)  # an honest 5-row index then "claims" too much
    with pytest.raises(ManifestError, match="claims .* bytes for 5 rows"):
        summary_lines(set_dir)


def test_side_files_are_bounded(tmp_path):
    big = sparse_file(tmp_path / "camera_intrinsic.json", 100 << 20)
    with pytest.raises(SideFileError, match="over the .*-byte limit for a side file"):
        read_mapping_file(big)
    deep = tmp_path / "meta.json"
    deep.write_text("[" * DEEP + "]" * DEEP)
    with pytest.raises(SideFileError, match="nested deeper"):
        read_mapping_file(deep)
    bomb = tmp_path / "calib.yaml"
    bomb.write_text(laughs(10))
    with pytest.raises(SideFileError, match="aliases are expanded"):
        read_mapping_file(bomb)


def test_parse_json_refuses_what_json_loads_cannot_bound():
    with pytest.raises(ParseError, match="nested deeper"):
        parse_json(b"[" * DEEP + b"]" * DEEP, "x.json")
    with pytest.raises(ParseError, match="not valid JSON"):
        parse_json(b"1" * 10_000, "x.json")
    with pytest.raises(ParseError, match="over the 10-byte limit"):
        parse_json(b"[" + b"1," * 10 + b"1]", "x.json", max_bytes=10)
    assert parse_json('{"a": [[1]]}', "x.json") == {"a": [[1]]}


# ------------------------------------------------------------------------------------------------ models, configs

@pytest.fixture
def cnn_export(tmp_path):
    export_encoder(tmp_path / "cnn", create_model("resnet18", width_mult=0.25), name="resnet18", input_size=64)
    return tmp_path / "cnn"


def test_a_model_json_asking_for_a_huge_input_is_refused_at_load(cnn_export):
    doc = json.loads((cnn_export / "model.json").read_text())
    for bad, msg in ((100_000, r"input size 100000 is outside \[32, 4096\]"), (0, "outside"),
                     (64.5, "not an integer"), ("64", "not an integer"), (True, "not an integer")):
        doc["input_size"] = bad
        (cnn_export / "model.json").write_text(json.dumps(doc))
        with pytest.raises(EncoderLoadError, match=msg):
            load_encoder(cnn_export)
    doc["input_size"] = 64
    (cnn_export / "model.json").write_text(json.dumps(doc))
    with pytest.raises(EncoderLoadError, match="input_size: input size 8192 is outside"):
        load_encoder(cnn_export, input_size=8192)
    assert load_encoder(cnn_export).input_size == 64


def test_a_deeply_nested_model_json_or_safetensors_header_is_refused(cnn_export, tmp_path):
    good = (cnn_export / "model.json").read_text()
    (cnn_export / "model.json").write_text(good[:-2] + ', "x": ' + "[" * DEEP + "]" * DEEP + "}")
    with pytest.raises(EncoderLoadError, match="model.json: nested deeper|model.json: not valid JSON"):
        load_encoder(cnn_export)
    (cnn_export / "model.json").write_text(good)
    header = b"[" * DEEP + b"]" * DEEP
    st = tmp_path / "deep.safetensors"
    st.write_bytes(struct.pack("<Q", len(header)) + header)
    with pytest.raises(WeightsError, match="deep.safetensors: the safetensors header: .*nested deeper"):
        safetensors_shapes(st)
    w = cnn_export / "model.safetensors"
    w.write_bytes(st.read_bytes())
    with pytest.raises(EncoderLoadError, match="nested deeper"):
        load_encoder(cnn_export)


def test_a_training_config_is_bounded(tmp_path):
    big = sparse_file(tmp_path / "big.yaml", 50 << 20)
    with pytest.raises(ConfigError, match="over the .*-byte limit for a config file"):
        load_config(str(big))
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(laughs(10))
    with pytest.raises(ConfigError, match="aliases are expanded"):
        load_config(str(bomb))
    with pytest.raises(ConfigError, match="override optim.base_lr: refused"):
        load_config("tiny", ["optim.base_lr=" + "[" * (MAX_NESTING + 1) + "]" * (MAX_NESTING + 1)])



def test_a_remote_mixture_is_sized_before_it_is_fetched(tmp_path, set_dir, monkeypatch):
    from _remote_servers import RangeHTTPServer

    monkeypatch.setenv("DEFM_REMOTE_CACHE", str(tmp_path / "remote-cache"))
    site = tmp_path / "site"
    site.mkdir()
    sparse_file(site / "huge.yaml", 100 << 20)
    (site / "bomb.yaml").write_text(laughs(10) + mixture_pointing("seed", "*b9", set_dir))
    server = RangeHTTPServer(site).start()
    try:
        with pytest.raises(MixtureError, match=f"huge.yaml: 104857600 bytes, over the {MAX_CONFIG_BYTES}-byte"):
            load_mixture(f"{server.url}/huge.yaml")
        assert server.body_bytes < 1024  # asked for its size (a one-byte range), never fetched
        with pytest.raises(MixtureError, match="bomb.yaml: refused, more than"):
            load_mixture(f"{server.url}/bomb.yaml")
    finally:
        server.stop()
