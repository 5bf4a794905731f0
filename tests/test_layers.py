"""The library is free of the application: `rune/` imports neither `app/` nor `teachers/`."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _imported_packages(path: Path) -> set[str]:
    """Top-level package of every module `path` imports, at any depth (functions included)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module":
            found |= {arg.value.split(".")[0] for arg in node.args if isinstance(arg, ast.Constant)}
    return found


def test_the_library_imports_neither_the_app_nor_the_teachers() -> None:
    offenders = {
        str(path.relative_to(ROOT)): sorted(_imported_packages(path) & {"app", "teachers"})
        for path in sorted((ROOT / "rune").rglob("*.py"))
    }
    assert {path: names for path, names in offenders.items() if names} == {}


def test_teachers_import_no_app() -> None:
    for path in sorted((ROOT / "teachers").rglob("*.py")):
        assert "app" not in _imported_packages(path), path


def test_the_check_sees_imports_inside_functions(tmp_path: Path) -> None:
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from app.server import App\n    import teachers.scripted\n")
    assert _imported_packages(module) == {"app", "teachers"}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imported_modules(path: Path, known: set[str]) -> set[str]:
    """The project's modules `path` imports anywhere (functions and TYPE_CHECKING blocks included):
    `from a.b import c` counts as `a.b.c` where that is a module, else as `a.b`."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found |= {
                f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in known else node.module
                for a in node.names
            }
    return found & known


def test_no_two_modules_import_each_other() -> None:
    paths = [p for package in ("rune", "app", "teachers") for p in sorted((ROOT / package).rglob("*.py"))]
    known = {_module_name(p) for p in paths}
    imports = {_module_name(p): _imported_modules(p, known) - {_module_name(p)} for p in paths}
    # A package's __init__ re-exports its modules, and they may import their siblings through it.
    circles = {
        tuple(sorted((a, b)))
        for a, targets in imports.items()
        for b in targets
        if a in imports.get(b, set()) and not (a.startswith(b + ".") or b.startswith(a + "."))
    }
    assert sorted(circles) == []
