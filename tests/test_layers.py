"""Imports run one way, lower floors never import higher ones: envs <- dynamics <- planning <- vsmbrl <- zoo / benchmark.

Every import statement of the package counts, those inside functions too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_vsmbrl"

#: The floor of each top-level module or subpackage of ``sb3_vsmbrl``; a module imports only from its floor or lower.
FLOORS = {
    # helpers that import nothing of the package
    "optim": 0,
    "cache": 0,
    # what an env is
    "envs": 0,
    # the on-board models
    "dynamics": 1,
    # the planner and its parts
    "scoring": 2,
    "planning": 2,
    "buffers": 2,
    # the algorithm
    "vsmbrl": 3,
    # what uses it
    "experts": 4,
    "evaluation": 4,
    "zoo": 4,
    "train": 4,
    "demo": 4,
    "benchmark": 4,
    "__init__": 4,
    "__main__": 4,
}


def _floor(module: str) -> int:
    """The floor of ``sb3_vsmbrl.X...`` or of the package itself (its ``__init__``, the top floor)."""
    parts = module.split(".")
    assert parts[0] == "sb3_vsmbrl"
    # ``sb3_vsmbrl.VSMBRL``, ``sb3_vsmbrl.__version__``: names the package's __init__ defines
    return FLOORS.get(parts[1], FLOORS["__init__"]) if len(parts) > 1 else FLOORS["__init__"]


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import of the package in the file, relative imports resolved."""
    relative = path.relative_to(PACKAGE.parent).with_suffix("")
    package = list(relative.parts[:-1])  # the package a relative import starts from (an __init__'s own)
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1] + ([base] if base else []))
            # ``from sb3_vsmbrl import envs`` imports the submodule ``sb3_vsmbrl.envs``
            names = [f"{base}.{alias.name}" for alias in node.names] if base == "sb3_vsmbrl" else [base]
            found += [(node.lineno, name) for name in names]
    return [(line, name) for line, name in found if name == "sb3_vsmbrl" or name.startswith("sb3_vsmbrl.")]


def _modules() -> list[Path]:
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def test_every_module_has_a_floor() -> None:
    for path in _modules():
        parts = path.relative_to(PACKAGE).with_suffix("").parts
        assert parts[0] in FLOORS, f"{path}: give sb3_vsmbrl.{parts[0]} a floor in FLOORS"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_imports_run_one_way(path: Path) -> None:
    parts = path.relative_to(PACKAGE).with_suffix("").parts
    own = FLOORS[parts[0]]
    upward = [f"line {line}: {name}" for line, name in _imports(path) if _floor(name) > own]
    assert not upward, f"sb3_vsmbrl.{'.'.join(parts)} (floor {own}) imports from a higher floor: {upward}"


#: SB3's modules that hold algorithms or policies; the rest of ``stable_baselines3.common`` is infrastructure.
_ALGORITHM_MODULES = ("base_class", "policies", "off_policy_algorithm", "on_policy_algorithm")


def _is_algorithm(module: str) -> bool:
    if module.startswith("sb3_contrib") or module == "stable_baselines3":
        return True
    if not module.startswith("stable_baselines3."):
        return False
    parts = module.split(".")
    return parts[1] != "common" or (len(parts) > 2 and parts[2] in _ALGORITHM_MODULES)


def test_envs_import_no_algorithm() -> None:
    """What an env is needs no algorithm: no SB3 or sb3-contrib algorithm, policy or base class under envs/."""
    for path in sorted((PACKAGE / "envs").glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        modules = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        modules += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not [m for m in modules if _is_algorithm(m)], path
