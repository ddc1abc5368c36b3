"""Imports run one way (entry points -> orchestration -> stages -> core): no cycle, no upward import."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "csa_lightning"
# module prefix -> modules it must never import (orchestration and entry points sit above everything)
FORBIDDEN = {
    "csa_lightning.evaluation": ("csa_lightning.pipeline", "csa_lightning.cli"),
    "csa_lightning.rl": ("csa_lightning.pipeline", "csa_lightning.cli", "csa_lightning.evaluation.protocol"),
    "csa_lightning.datamodules": ("csa_lightning.pipeline", "csa_lightning.cli", "csa_lightning.evaluation"),
    "csa_lightning.modules": ("csa_lightning.pipeline", "csa_lightning.cli", "csa_lightning.evaluation"),
    "csa_lightning.copilots": ("csa_lightning.pipeline", "csa_lightning.cli", "csa_lightning.evaluation", "csa_lightning.callbacks"),
    "csa_lightning.diffusion": ("csa_lightning.",),
    "csa_lightning.envs": ("csa_lightning.pipeline", "csa_lightning.cli", "csa_lightning.evaluation", "csa_lightning.modules"),
    "csa_lightning.pipeline": ("csa_lightning.cli",),
}


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path) -> set[str]:
    """Every module this file imports (lazy imports included, TYPE_CHECKING blocks skipped)."""
    tree = ast.parse(path.read_text())
    skipped = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)
               for child in node.body for n in ast.walk(child)}
    name, out = module_name(path), set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".")[: len(name.split(".")) - node.level + (path.name == "__init__.py")]
                base = ".".join(parts + ([base] if base else []))
            out |= {base} | {f"{base}.{a.name}" for a in node.names}
    return {m for m in out if m.startswith("csa_lightning")}


def graph() -> dict[str, set[str]]:
    files = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    edges = {m: {t for t in imports_of(p) if t in files and t != m} for m, p in files.items()}
    # a package's __init__ re-exports its children: child -> parent-package edges are not cycles
    return {m: {t for t in ts if not m.startswith(t + ".")} for m, ts in edges.items()}


def find_cycle(edges: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in sorted(edges[m]):
            if state.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in state and (found := visit(t)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state and (found := visit(m)):
            return found
    return None


def test_the_package_has_no_import_cycle():
    cycle = find_cycle(graph())
    assert cycle is None, " -> ".join(cycle)


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_imports_run_one_way():
    bad = []
    for module, targets in graph().items():
        for prefix, forbidden in FORBIDDEN.items():
            if module == prefix or module.startswith(prefix + "."):
                inside = [t for t in targets if t == prefix or t.startswith(prefix + ".")]
                bad += [f"{module} imports {t}" for t in targets if t not in inside and any(t == f or t.startswith(f) for f in forbidden)]
    assert not bad, bad
