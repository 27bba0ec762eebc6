"""The package layout on disk, pyproject.toml's explicit package list and the README's layout table agree: a new
subpackage that is not listed would be missing from a wheel, and one missing from the README is undocumented."""
from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _packages_on_disk() -> set[str]:
    pkgs = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "defm_data").rglob("__init__.py")}
    if (REPO / "converters" / "__init__.py").is_file():
        pkgs.add("defm_data.converters")  # installed from converters/ at the repository root
    return pkgs


def test_pyproject_lists_every_subpackage():
    setup = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(setup["packages"])
    on_disk = _packages_on_disk()
    assert on_disk - listed == set(), "subpackages missing from [tool.setuptools] packages"
    assert listed - on_disk == set(), "packages listed in pyproject.toml that do not exist"
    assert setup["package-dir"]["defm_data.converters"] == "converters"


def test_readme_layout_table_names_every_package():
    text = (REPO / "README.md").read_text()
    section = text.split("## Layout", 1)[1].split("\n## ", 1)[0]
    named = set(re.findall(r"`(?:defm_data/)?([a-z_]+(?:/[a-z_]+)*)/`", section))
    for pkg in sorted(_packages_on_disk() - {"defm_data"}):
        rel = pkg.removeprefix("defm_data.").replace(".", "/")
        assert rel in named, f"README layout table does not name {rel}/"
