"""The package's layout is its architecture (docs/design.md, "The package at a glance"):
each layer imports only the layers it may, no module imports another's private names, and
the command modules at the top only forward to their code."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

pytestmark = pytest.mark.serial_only  # reads the source: nothing depends on the rank count

PACKAGE = Path(__file__).resolve().parents[1] / "gimp_par"

# layer -> the gimp_par layers it may import (docs/design.md)
ALLOWED = {
    "errors": set(),
    "memory": {"errors"},
    "config": {"config", "errors"},
    "kernels": {"kernels"},
    "domain": {"domain", "config", "kernels", "errors"},
    "method": {"method", "domain", "config", "kernels", "errors", "memory"},
    "run": {"run", "method", "domain", "config", "kernels", "errors", "memory"},
    "tools": {"tools", "run", "method", "domain", "config", "kernels", "errors", "memory"},
}
COMMANDS = {"__main__", "case", "bench", "bench_transfer", "study", "validate", "checks",
            "convergence", "scaling", "plot_lobovsky", "plot"}


def layer_of(path: Path) -> str:
    """The layer of a module of the package: its subpackage, or its own name at the top."""
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else rel.stem


def imports_of(path: Path) -> list[tuple[str, list[str]]]:
    """(module, imported names) of every `import gimp_par.X` / `from gimp_par.X import ...`."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 \
                and node.module.split(".")[0] == "gimp_par":
            found.append((node.module, [a.name for a in node.names]))
        elif isinstance(node, ast.Import):
            found += [(a.name, []) for a in node.names if a.name.split(".")[0] == "gimp_par"]
    return found


def package_modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_module_belongs_to_a_layer_or_is_a_command():
    layers = {layer_of(p) for p in package_modules()} - {"__init__"}
    assert layers <= set(ALLOWED) | COMMANDS, sorted(layers - set(ALLOWED) - COMMANDS)


@pytest.mark.parametrize("path", package_modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_follow_the_layers(path: Path):
    me = layer_of(path)
    if me in COMMANDS or me == "__init__":
        return
    wrong = []
    for module, names in imports_of(path):
        parts = module.split(".")
        # `from gimp_par import X` names the layer X; `gimp_par.X.y` names layer X
        targets = names if len(parts) == 1 else [parts[1]]
        wrong += [f"{module} ({t})" for t in targets if t not in ALLOWED[me] | {"__version__"}]
    assert not wrong, f"{me} may import {sorted(ALLOWED[me])}, not {wrong}"


@pytest.mark.parametrize("path", package_modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_private_names_across_modules(path: Path):
    private = [f"{m}.{n}" for m, names in imports_of(path) for n in names
               if n.startswith("_") and n != "__version__"]
    assert not private, private


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_command_modules_only_forward(name: str):
    """A command module imports its main from tools/, config/ or run/ and calls it."""
    tree = ast.parse((PACKAGE / f"{name}.py").read_text())
    defs = [n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.ClassDef)]
    assert not defs, f"gimp_par/{name}.py defines {[d.name for d in defs]}"
    mains = [m for m, names in imports_of(PACKAGE / f"{name}.py") if "main" in names]
    assert len(mains) == 1 and mains[0].split(".")[1] in {"tools", "config", "run"}, mains
