"""Depth file readers and the folder converter on every supported file type."""
from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from defm_data import iter_samples
from defm_data.convert.sources.depthio import DepthReadError, read_depth_file, read_pfm, read_pgm_raw
from defm_data.convert.engine import ConvertSpec, convert


def _write_pfm(path, arr: np.ndarray, little: bool = True) -> None:
    h, w = arr.shape
    scale = -1.0 if little else 1.0
    body = arr[::-1].astype("<f4" if little else ">f4").tobytes()
    path.write_bytes(f"Pf\n{w} {h}\n{scale}\n".encode() + body)


@pytest.mark.parametrize("little", [True, False])
def test_pfm_both_byte_orders_and_row_order(tmp_path, little):
    arr = np.arange(12, dtype=np.float32).reshape(3, 4) / 7
    _write_pfm(tmp_path / "a.pfm", arr, little)
    out = read_pfm(tmp_path / "a.pfm")
    assert out.dtype == np.float32 and np.array_equal(out, arr)
    (tmp_path / "t.pfm").write_bytes((tmp_path / "a.pfm").read_bytes()[:-5])
    with pytest.raises(DepthReadError, match="truncated"):
        read_pfm(tmp_path / "t.pfm")


def test_tiff_float_and_uint16(tmp_path):
    f = (np.arange(20, dtype=np.float32).reshape(4, 5) + 0.25)
    u = np.arange(20, dtype=np.uint16).reshape(4, 5) * 1000
    cv2.imwrite(str(tmp_path / "f.tiff"), f)
    cv2.imwrite(str(tmp_path / "u.tif"), u)
    assert np.array_equal(read_depth_file(tmp_path / "f.tiff"), f)
    assert np.array_equal(read_depth_file(tmp_path / "u.tif"), u)


def test_pgm_byte_order(tmp_path):
    raw = np.array([[1, 2, 840], [2047, 0, 1000]], np.uint16)
    (tmp_path / "le.pgm").write_bytes(b"P5\n# comment\n3 2\n65535\n" + raw.astype("<u2").tobytes())
    assert np.array_equal(read_pgm_raw(tmp_path / "le.pgm", byteorder="<"), raw)
    assert not np.array_equal(read_pgm_raw(tmp_path / "le.pgm", byteorder=">"), raw)


def test_npy_refuses_pickles(tmp_path):
    np.save(tmp_path / "o.npy", np.array([object()], dtype=object), allow_pickle=True)
    with pytest.raises(DepthReadError, match="o.npy"):
        read_depth_file(tmp_path / "o.npy")


def test_folder_mixed_types_exact_metres(tmp_path, realdata):
    tree = tmp_path / "in"
    tree.mkdir()
    cups = sorted((realdata / "defm_examples/cups").glob("*.png"))[0]
    shutil.copy(cups, tree / "cups.png")  # real 8-bit 3-channel, centimetres
    _write_pfm(tree / "m.pfm", np.full((3, 4), 2.5, np.float32))
    np.save(tree / "m.npy", np.full((3, 4), 7.0, np.float32))
    cv2.imwrite(str(tree / "mm.tiff"), np.full((3, 4), 1234, np.uint16))
    out = tmp_path / "s"
    s = convert(ConvertSpec(source="folder", root=str(tree), out=str(out), options={"scale": 0.01},
                            curation={"min_valid_fraction": 0.0}), progress=False)
    assert s.num_samples == 4 and not s.skipped
    got = {x["meta"]["origin"]["path"]: x["depth"] for x in iter_samples(out)}
    raw = cv2.imread(str(cups), cv2.IMREAD_UNCHANGED)
    assert raw.ndim == 3 and raw.dtype == np.uint8
    assert np.array_equal(got["cups.png"], raw[..., 0].astype(np.float32) / np.float32(100))
    # float files are multiplied by --scale too (stored as float16)
    np.testing.assert_allclose(got["m.pfm"], 0.025, rtol=1e-3)
    np.testing.assert_allclose(got["m.npy"], 0.07, rtol=1e-3)
    assert np.array_equal(got["mm.tiff"], np.full((3, 4), np.float32(12.34)))
