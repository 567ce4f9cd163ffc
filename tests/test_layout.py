"""The layout's import contract: `agent.vision` never imports `robot` (nor the cell tooling),
`robot` never imports `agent`, `schemas` imports neither. Checked on the source (every import
statement, at any depth, lazy ones inside functions included), so a violation fails here before
it hides a dependency."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from tests.conftest import REPO

RULES = {  # package directory -> module prefixes it must never import
    "agent/vision": ("robot", "agent.cell"),
    "robot": ("agent",),
    "schemas": ("agent", "robot"),
}


def imported_modules(path: Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.lineno, node.module))
    return out


def violations(package: str, forbidden: tuple[str, ...]) -> list[str]:
    bad = []
    for path in sorted((REPO / package).rglob("*.py")):
        for line, mod in imported_modules(path):
            if any(mod == f or mod.startswith(f + ".") for f in forbidden):
                bad.append(f"{path.relative_to(REPO)}:{line} imports {mod}")
    return bad


@pytest.mark.parametrize("package", sorted(RULES))
def test_import_contract(package):
    assert (REPO / package).is_dir()
    assert violations(package, RULES[package]) == []


def test_the_checker_sees_lazy_imports(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("def f():\n    from robot.arm import Arm\n    import agent.cell.sim\n")
    assert [m for _, m in imported_modules(p)] == ["robot.arm", "agent.cell.sim"]


def test_every_package_is_installed():
    """pyproject lists the packages by hand (config/ ships as pickcell_config): none is forgotten."""
    import tomllib

    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(REPO).parts) for top in ("agent", "robot", "schemas")
             for p in (REPO / top).rglob("__init__.py")}
    assert found | {"pickcell_config"} == listed
