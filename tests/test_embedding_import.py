"""Embeddings computed elsewhere, imported as Parquet: aligned by (source, key) whatever their order, every
problem counted or refused with the file named — never a silent misalignment."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from _setmaker import make_set

from defm_data.curate.store import load_mixture_embeddings
from defm_data.curate.store_manifest import StoreError


@pytest.fixture(scope="module")
def mix(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("import-mix")
    make_set(root / "a", "a", [5, 4])
    make_set(root / "b", "b", [6])
    (root / "mix.yaml").write_text("sources:\n  - {name: a, path: a, weight: 1}\n  - {name: b, path: b, weight: 1}\n")
    return root


KEYS = [("a", f"a_{i:06d}") for i in range(9)] + [("b", f"b_{i:06d}") for i in range(6)]


def _vec(i: int, d: int = 8) -> list[float]:
    return [float(i + 1)] + [float(j) / 10 for j in range(d - 1)]


def _write(path: Path, rows: list[tuple[str, str, list[float] | None]], *, fixed: int | None = None,
           value=pa.float32(), **columns) -> Path:
    emb_type = pa.list_(value, fixed) if fixed else pa.list_(value)
    cols = {"source": pa.array([r[0] for r in rows], pa.string()), "key": pa.array([r[1] for r in rows], pa.string()),
            "embedding": pa.array([r[2] for r in rows], emb_type), **columns}
    pq.write_table(pa.table(cols), path)
    return path


def _load(mix: Path, emb: Path, tmp_path: Path, **kw):
    return load_mixture_embeddings(mix / "mix.yaml", emb, cache_dir=tmp_path / "cache", **kw)


def test_an_import_in_any_order_lands_on_its_rows_with_counted_gaps(mix, tmp_path):
    rows = [(s, k, _vec(i)) for i, (s, k) in enumerate(KEYS)]
    rows[3] = (rows[3][0], rows[3][1], [float("nan")] + _vec(3)[1:])  # nonfinite
    rows[10] = (rows[10][0], rows[10][1], [0.0] * 8)  # zero
    rows[12] = (rows[12][0], rows[12][1], None)  # a null embedding: no_embedding
    del rows[7]  # no row at all: no_embedding
    order = np.random.default_rng(0).permutation(len(rows))
    folder = tmp_path / "emb"
    folder.mkdir()
    shuffled = [rows[i] for i in order]
    _write(folder / "part-0.parquet", shuffled[:6])
    _write(folder / "part-1.parquet", shuffled[6:], extra=pa.array(range(len(shuffled) - 6)))  # extra columns are fine
    e = _load(mix, folder, tmp_path)
    assert e.n == 15 and e.dim == 8 and e.vectors.dtype == np.float32 and e.sources == ("a", "b")
    assert e.keys.to_pylist() == [k for _, k in KEYS]
    assert e.status.tolist() == [0, 0, 0, 2, 0, 0, 0, 1, 0, 0, 3, 0, 1, 0, 0]
    assert e.status_counts() == {"ok": 11, "no_embedding": 2, "nonfinite_embedding": 1, "zero_embedding": 1}
    for i in np.flatnonzero(e.status == 0):
        assert e.vectors[i].tolist() == pytest.approx(_vec(int(i)))
    assert not e.vectors[[3, 7, 10, 12]].any()  # what is not usable holds zeros
    assert e.info["status"]["no_embedding"] == 2 and e.info["origin"] == "import"
    # float16 imports stay float16, and a fixed-size list is read the same way
    _write(tmp_path / "f16.parquet", [(s, k, _vec(i)) for i, (s, k) in enumerate(KEYS)], fixed=8, value=pa.float16())
    h = _load(mix, tmp_path / "f16.parquet", tmp_path)
    assert h.vectors.dtype == np.float16 and h.status_counts()["ok"] == 15
    assert h.digest != e.digest


def test_keys_not_in_the_mixture_are_an_error_or_counted(mix, tmp_path):
    rows = [(s, k, _vec(i)) for i, (s, k) in enumerate(KEYS[:-2])] + [("b", "b_999999", _vec(0)),
                                                                     ("nosuch", "a_000001", _vec(0))]
    f = _write(tmp_path / "x.parquet", rows)
    with pytest.raises(StoreError, match=r"x\.parquet: 2 embedding\(s\) whose \(source, key\) is not in the mixture, "
                                         r"e\.g\. 'b/b_999999', 'nosuch/a_000001'"):
        _load(mix, f, tmp_path)
    e = _load(mix, f, tmp_path, unknown_keys="count")
    assert e.info["unknown_keys"]["count"] == 2 and sorted(e.info["unknown_keys"]["examples"]) == \
        ["b/b_999999", "nosuch/a_000001"]
    assert e.status_counts()["no_embedding"] == 2


@pytest.mark.parametrize("case, message", [
    ("mixed_dims", r"mixed dimensions: key 'a_000004' has 5 values where the others have 8"),
    ("duplicate", r"the key 'a_000002' of source 'a' has a second embedding"),
    ("int_key", r"column 'key' is int64, not strings"),
    ("strings", r"column 'embedding' is list<.*: string>, not a list of float16, float32 or float64"),
    ("no_column", r"no column embedding"),
    ("null_key", r"row 1 has a null key"),
    ("huge_dim", r"row group 0 holds 1000000 embedding values for 1 rows, more than 65536 a row"),
    ("huge_fixed", r"embeddings of 100000 values; at most 65536 are read"),
    ("too_many_rows", r"its footer claims 16 rows, more than the mixture's 15 samples"),
    ("not_parquet", r"not a readable Parquet file"),
])
def test_bad_imports_are_refused_naming_the_file(mix, tmp_path, case, message):
    good = [(s, k, _vec(i)) for i, (s, k) in enumerate(KEYS)]
    f = tmp_path / f"{case}.parquet"
    if case == "mixed_dims":
        good[4] = (good[4][0], good[4][1], [1.0] * 5)
        _write(f, good)
    elif case == "duplicate":
        _write(f, good[:9] + [good[2]])
    elif case == "int_key":
        pq.write_table(pa.table({"source": ["a"], "key": [1], "embedding": [[1.0]]}), f)
    elif case == "strings":
        pq.write_table(pa.table({"source": ["a"], "key": ["a_000000"], "embedding": [["x"]]}), f)
    elif case == "no_column":
        pq.write_table(pa.table({"source": ["a"], "key": ["a_000000"]}), f)
    elif case == "null_key":
        pq.write_table(pa.table({"source": ["a", "a"], "key": ["a_000000", None], "embedding": [[1.0], [2.0]]}), f)
    elif case == "huge_dim":
        _write(f, [("a", "a_000000", [0.5] * 1_000_000)])
    elif case == "huge_fixed":
        _write(f, [("a", "a_000000", [0.5] * 100_000)], fixed=100_000, value=pa.float16())
    elif case == "too_many_rows":
        _write(f, good + [("a", "a_000000", _vec(0))])
    elif case == "not_parquet":
        f.write_bytes(b"PAR1" + b"\0" * 100)
    with pytest.raises(StoreError, match=rf"{case}\.parquet: .*{message}|{case}\.parquet: {message}"):
        _load(mix, f, tmp_path)


def test_dimensions_must_agree_across_files_and_mixture_keys_must_be_unique(mix, tmp_path):
    folder = tmp_path / "two"
    folder.mkdir()
    _write(folder / "0.parquet", [(s, k, _vec(i)) for i, (s, k) in enumerate(KEYS[:9])])
    _write(folder / "1.parquet", [(s, k, _vec(i, 4)) for i, (s, k) in enumerate(KEYS[9:])], fixed=4)
    with pytest.raises(StoreError, match=r"1\.parquet: embeddings of 4 values where the others have 8"):
        _load(mix, folder, tmp_path)
    # a mixture whose source holds the same key twice cannot be aligned by key
    make_set(tmp_path / "a2", "a", [3])
    (tmp_path / "dup.yaml").write_text(f"sources:\n  - {{name: a, path: [{mix / 'a'}, {tmp_path / 'a2'}], "
                                       "weight: 1}\n")
    _write(tmp_path / "ok.parquet", [(s, k, _vec(i)) for i, (s, k) in enumerate(KEYS[:9])])
    with pytest.raises(StoreError, match=r"the key 'a_00000[0-2]' is in it twice"):
        load_mixture_embeddings(tmp_path / "dup.yaml", tmp_path / "ok.parquet", cache_dir=tmp_path / "cache")


def test_a_damaged_cache_entry_is_rebuilt(mix, tmp_path):
    f = _write(tmp_path / "e.parquet", [(s, k, _vec(i)) for i, (s, k) in enumerate(KEYS)])
    e = _load(mix, f, tmp_path)
    entry = next(p for p in (tmp_path / "cache").iterdir() if not p.name.startswith("."))
    (entry / "status.npy").write_bytes(b"garbage")
    again = _load(mix, f, tmp_path)
    assert again.status.tolist() == e.status.tolist() and again.digest == e.digest
