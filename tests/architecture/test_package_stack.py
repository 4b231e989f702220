"""The package stack is one-way and the modules form no cycle (docs/architecture.md).

firmware_bridge <- onboard <- sim <- offboard, and calib -> onboard: a package imports only
packages below it (calib: onboard and firmware_bridge; nothing imports calib). Every import
counts, including those inside functions: a lazy import is still a dependency, and a cycle
hidden in a function is still a cycle.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RANK = {"firmware_bridge": 0, "onboard": 1, "sim": 2, "offboard": 3}
ALLOWED = {p: {q for q, r in RANK.items() if r <= RANK[p]} for p in RANK}
ALLOWED["calib"] = {"calib", "onboard", "firmware_bridge"}
GENERATED = ("onboard/cloud/oip/",)  # protoc output


def modules() -> dict[str, Path]:
    out = {}
    for pkg in ALLOWED:
        for path in (ROOT / pkg).rglob("*.py"):
            rel = path.relative_to(ROOT).as_posix()
            if rel.startswith(GENERATED):
                continue
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def imports_of(name: str, path: Path, known: set[str]) -> set[str]:
    """Project modules ``name`` imports (``from pkg import module`` resolves to the module)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            targets = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def graph() -> dict[str, set[str]]:
    mods = modules()
    known = set(mods)
    g = {name: imports_of(name, path, known) for name, path in mods.items()}
    for name in g:  # importing a submodule runs its package's __init__, not the reverse
        g[name] = {t for t in g[name] if not name.startswith(t + ".")}
    return g


def test_no_upward_import():
    bad = []
    for name, targets in graph().items():
        pkg = name.split(".")[0]
        bad += [f"{name} imports {t}" for t in sorted(targets)
                if t.split(".")[0] not in ALLOWED[pkg]]
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_onboard_never_imports_sim():
    bad = [f"{n} -> {t}" for n, ts in graph().items() if n.startswith("onboard")
           for t in ts if t.startswith("sim")]
    assert not bad, bad


def cycles(g: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in g.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle():
    found = cycles(graph())
    assert not found, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("g, expect", [
    ({"a": {"b"}, "b": {"a"}}, [["a", "b"]]),
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
])
def test_the_cycle_finder_finds_cycles(g, expect):
    assert cycles(g) == expect
