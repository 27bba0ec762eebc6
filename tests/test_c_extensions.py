"""The optional C extensions: built wherever the install finds a compiler.

``optional = true`` in pyproject.toml lets the package install without a compiler (each module then falls back to
numpy or OpenCV with the same results), but it also hides a broken build: this test is what notices one.
"""
from __future__ import annotations

import importlib
import shutil
import tomllib
from pathlib import Path

import pytest

EXTENSIONS = [e["name"] for e in tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
              ["tool"]["setuptools"]["ext-modules"]]


def test_pyproject_declares_the_extensions():
    assert {"defm_data.format._counts", "defm_data.data._log1p3"} <= set(EXTENSIONS)


@pytest.mark.parametrize("name", EXTENSIONS)
def test_every_extension_is_built_wherever_a_compiler_is(name):
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler: the package runs its fallbacks")
    try:
        importlib.import_module(name)
    except ImportError as e:
        pytest.fail(f"make install should have built {name} ({e})")
