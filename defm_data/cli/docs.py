"""Generate cli.md from the Typer app (``make cli-doc``; tests/test_cli.py fails when cli.md is stale)."""
from __future__ import annotations

from typing import Any

import typer.main


def _walk(cmd: Any, path: list[str]):
    yield path, cmd
    if hasattr(cmd, "commands"):  # a group (typer vendors its own click, so no isinstance checks)
        for name in sorted(cmd.commands):
            yield from _walk(cmd.commands[name], path + [name])


def _param_line(p: Any) -> str:
    if p.param_type_name == "argument":
        return f"| `{p.name.upper()}` | argument{' (required)' if p.required else ''} | {getattr(p, 'help', '') or ''} |"
    names = " / ".join(f"`{o}`" for o in p.opts + p.secondary_opts)
    default = "" if p.default is None or p.required else f"`{p.default}`"
    if isinstance(p.default, (list, tuple)) and not p.default:
        default = ""
    if p.required:
        default = "required"
    help_ = (p.help or "").replace("|", "\\|").replace("\n", " ")
    return f"| {names} | {default} | {help_} |"


def render() -> str:
    from . import app

    root = typer.main.get_command(app)
    out = ["# defm-data command reference", "",
           "Generated from the Typer app by `make cli-doc` (`python -m defm_data.cli.docs > cli.md`); "
           "`tests/test_cli.py` fails when this file is out of date.", ""]
    for path, cmd in _walk(root, ["defm-data"]):
        if cmd.hidden:
            continue
        title = " ".join(path)
        out += [f"{'#' * min(len(path) + 1, 4)} `{title}`", ""]
        help_text = (cmd.help or "").strip()
        for para in help_text.split("\n\n"):
            if para.startswith("\b\n"):  # a no-rewrap block (a converter's layout): keep it verbatim
                out += ["```", para[2:], "```", ""]
            elif para:
                out += [para, ""]
        params = [p for p in cmd.params if p.name not in ("help",) and not getattr(p, "hidden", False)]
        if params:
            out += ["| parameter | default | meaning |", "| --- | --- | --- |"]
            out += [_param_line(p) for p in params]
            out.append("")
    return "\n".join(out).rstrip() + "\n"


if __name__ == "__main__":
    print(render(), end="")
