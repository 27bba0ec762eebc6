"""The import contract in pyproject.toml ([tool.importlinter]) holds: layers from the CLI down to the format, no
cycle between the modules of any package, and the independent packages know nothing of each other. A second test
shows that the same tool reports an upward import and a cycle in a package built for the purpose."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LINT = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
        "sys.exit(lint_imports_command())"]


def _lint(*args: str, cwd: Path, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([*LINT, "--no-cache", *args], cwd=cwd, capture_output=True, text=True,
                          env={**os.environ, **(env or {})}, timeout=300)


def test_package_keeps_its_import_contract():
    res = _lint("--config", str(REPO / "pyproject.toml"), cwd=REPO)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "4 kept, 0 broken" in res.stdout


def test_the_contract_tool_catches_an_upward_import_and_a_cycle(tmp_path):
    pkg = tmp_path / "layered"
    for name, body in {"__init__.py": "", "top.py": "from . import low\n",
                       "low/__init__.py": "", "low/a.py": "from . import b\nfrom .. import top\n",
                       "low/b.py": "from . import a\n"}.items():
        (pkg / name).parent.mkdir(parents=True, exist_ok=True)
        (pkg / name).write_text(body)
    cfg = tmp_path / "contract.toml"
    cfg.write_text(textwrap.dedent("""
        [tool.importlinter]
        root_package = "layered"

        [[tool.importlinter.contracts]]
        name = "layers"
        type = "layers"
        containers = ["layered"]
        layers = ["top", "low"]

        [[tool.importlinter.contracts]]
        name = "acyclic"
        type = "acyclic_siblings"
        ancestors = ["layered"]
        """))
    res = _lint("--config", str(cfg), cwd=tmp_path, env={"PYTHONPATH": str(tmp_path)})
    assert res.returncode == 1, res.stdout + res.stderr
    assert "0 kept, 2 broken" in res.stdout
    assert "layered.low.a -> layered.top" in res.stdout
