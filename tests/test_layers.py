"""The import rules between the packages (the README's architecture picture), checked on the source.

Every ``import`` statement of every module is read from its syntax tree, including the ones inside
functions, so a lazy import that runs up the layers fails here as well as a top-level one.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PACKAGES = {
    "parco": "parco",
    "core": "core",
    "model": "model",
    "export": "export",
    "service": "service",
    "clients": "clients",
    "bench": "bench",
    "v1": "proto/parco/v1",
}
"""Package (``parco.<name>``; ``parco`` itself is the command line) -> its folder in the repository
(``parco.v1``: the protocol's generated messages and stubs)."""

ALLOWED: dict[str, set[str]] = {
    "core": set(),
    "v1": set(),
    "model": {"core"},
    "service": {"core", "v1"},
    "clients": {"core", "v1"},
    "export": {"core", "model"},
    "bench": {"core", "model", "export", "service", "clients", "v1"},
    "parco": {"core", "model", "export", "service", "clients", "bench", "v1"},
}
"""Which of our packages each package may import (``parco`` itself, the version, is open to all)."""

NO_TRAINING: set[str] = {"core", "v1", "service", "clients"}
"""Packages that must run on the runtime install: no torch, onnx or matplotlib, not even lazily."""
TRAINING_ONLY = ("torch", "onnx", "matplotlib")

OLD_TOP_LEVEL = {"model", "service", "export", "clients", "bench", "core"}
"""Top-level names the packages had before the ``parco`` namespace; nothing may import them."""


def imports(folder: str) -> list[tuple[str, int, str]]:
    """(file, line, imported module) for every import under a package folder, at any depth."""
    found = []
    for path in sorted((ROOT / folder).rglob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                assert node.level == 0, f"{path}:{node.lineno}: relative import; write parco.<package>..."
                names = [node.module or ""]
                if node.module == "parco":
                    names = [f"parco.{a.name}" for a in node.names]
            else:
                continue
            rel = str(path.relative_to(ROOT))
            found += [(rel, node.lineno, name) for name in names]
    return found


def package_of(module: str) -> str | None:
    """Which of our packages a module belongs to (None for third-party and the standard library)."""
    parts = module.split(".")
    if parts[0] != "parco":
        return None
    if len(parts) == 1 or parts[1] in ("cli", "__version__", "__main__"):
        return "parco"
    return parts[1]


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_package_imports_only_the_layers_below_it(package):
    bad = []
    for file, line, module in imports(PACKAGES[package]):
        top = module.split(".")[0]
        if top in OLD_TOP_LEVEL:
            bad.append(f"{file}:{line}: imports {module} (write parco.{module})")
            continue
        if package in NO_TRAINING and top in TRAINING_ONLY:
            bad.append(f"{file}:{line}: imports {module}, which the runtime install does not have")
        target = package_of(module)
        if target is None or target == package or module in ("parco", "parco.__version__"):
            continue
        if target in ALLOWED[package]:
            continue
        bad.append(f"{file}:{line}: parco.{package} may not import {module}")
    assert not bad, "\n".join(bad)


def test_the_rules_catch_a_violation(tmp_path, monkeypatch):
    """The check itself: an upward import, a lazy torch import and an old top-level name are all found."""
    (tmp_path / "core").mkdir()
    (tmp_path / "core" / "x.py").write_text(
        "import numpy\nfrom parco.service.engine import Engine\n"
        "def f():\n    import torch\n"
        "import model.data\n"
    )
    monkeypatch.setitem(globals(), "ROOT", tmp_path)
    with pytest.raises(AssertionError) as e:
        test_package_imports_only_the_layers_below_it("core")
    msg = str(e.value)
    assert "may not import parco.service.engine" in msg
    assert "imports torch" in msg
    assert "imports model.data (write parco.model.data)" in msg


def test_every_package_folder_is_mapped_in_pyproject():
    """The folders and the ``parco`` namespace stay in step: each folder is one installed subpackage."""
    text = (ROOT / "pyproject.toml").read_text()
    for package, folder in PACKAGES.items():
        name = "parco" if package == "parco" else f"parco.{package}"
        assert f'"{name}" = "{folder}"' in text
