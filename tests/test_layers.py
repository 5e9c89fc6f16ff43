"""One way down: every subpackage imports only the ones below it, function-level imports
included (an import inside a function is still a dependency)."""

from __future__ import annotations

import ast
from pathlib import Path

import pagtm

ROOT = Path(pagtm.__file__).parent
# Bottom first. pagtm/__init__.py (the public API) may import anything.
LAYERS = ["errors", "cache", "kernels", "merging", "models", "bench", "vpr", "viz", "cli"]


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every pagtm import in ``path``."""
    module = ["pagtm", *path.relative_to(ROOT).with_suffix("").parts]  # .../__init__ for a package
    package = module[:-1]  # the package a relative import starts from (a package's __init__ names it)
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                names = [".".join(base + [node.module])] if node.module else [".".join(base + [a.name]) for a in node.names]
            else:
                names = [node.module or ""]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        out += [(node.lineno, n) for n in names if n == "pagtm" or n.startswith("pagtm.")]
    return out


def _layer(module: str) -> str | None:
    parts = module.split(".")
    name = parts[1] if len(parts) > 1 else None
    return name if name in LAYERS else None


def upward_imports() -> list[str]:
    bad = []
    for path in sorted(ROOT.rglob("*.py")):
        me = _layer(".".join(["pagtm", *path.relative_to(ROOT).with_suffix("").parts]))
        if me is None:
            continue
        for line, target in _imports(path):
            other = _layer(target)
            if other is None and target == "pagtm":
                other = "cli"  # the package root is the public API, above everything
            if other is not None and LAYERS.index(other) > LAYERS.index(me):
                bad.append(f"{path.relative_to(ROOT)}:{line} ({me}) imports {target} ({other})")
    return bad


def test_no_subpackage_imports_one_above_it():
    assert upward_imports() == []


def test_the_check_sees_a_function_level_import(tmp_path, monkeypatch):
    """The check itself: a lower file importing a higher one inside a function is reported."""
    fake = tmp_path / "pagtm"
    (fake / "merging").mkdir(parents=True)
    (fake / "vpr").mkdir()
    (fake / "__init__.py").write_text("")
    (fake / "merging" / "__init__.py").write_text("def f():\n    from ..vpr import tune\n")
    (fake / "vpr" / "__init__.py").write_text("from ..merging import f\n")
    import sys

    monkeypatch.setattr(sys.modules[__name__], "ROOT", fake)
    assert upward_imports() == ["merging/__init__.py:2 (merging) imports pagtm.vpr (vpr)"]
