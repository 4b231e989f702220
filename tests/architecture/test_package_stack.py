"""The package stack is one-way and the modules form no cycle (docs/architecture.md).

firmware_bridge <- onboard <- sim <- offboard, and calib -> onboard: a package imports only
packages below it (calib: onboard and firmware_bridge; nothing imports calib). Every dependency
counts: imports inside functions (a lazy import is still a dependency), module names in strings
(``importlib.import_module("onboard.drive")``: the lazy command parsers) and ``-m`` process
starts (``[python, "-m", "onboard", "drive"]`` runs ``onboard.__main__``). A cycle hidden in a
function or a string is still a cycle. A child process is a dependency for the stack (a package
starts only packages below it) but no cycle: it imports in its own interpreter, so a command that
starts its own package's CLI (``sim demo`` -> ``sim serve``) is fine.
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
# The one process start against the stack: the demo stands the whole system up on loopback the
# way a user does, the cloud server (`python -m offboard serve`) included; offboard's code never
# runs in the demo's interpreter.
UPWARD_STARTS = {("sim.demo", "offboard.__main__")}


def modules(root: Path = ROOT, packages=tuple(ALLOWED)) -> dict[str, Path]:
    out = {}
    for pkg in packages:
        for path in (root / pkg).rglob("*.py"):
            rel = path.relative_to(root).as_posix()
            if rel.startswith(GENERATED):
                continue
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


def resolve(target: str, known: set[str]) -> str | None:
    """The project module ``target`` names: itself, or the nearest package above it."""
    while target and target not in known:
        target = target.rpartition(".")[0]
    return target or None


def process_starts(tree: ast.AST, known: set[str]) -> set[str]:
    """Modules a ``[..., "-m", "pkg", ...]`` list or tuple runs: ``pkg.__main__`` if it has one."""
    found = set()
    for node in ast.walk(tree):
        if not isinstance(node, (ast.List, ast.Tuple)):
            continue
        items = [e.value if isinstance(e, ast.Constant) else None for e in node.elts]
        for flag, name in zip(items, items[1:], strict=False):
            if flag == "-m" and isinstance(name, str) and name in known:
                found.add(f"{name}.__main__" if f"{name}.__main__" in known else name)
    return found


def string_imports(tree: ast.AST, known: set[str]) -> set[str]:
    """Dotted project module names written as strings: what importlib is handed."""
    return {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant)
            and isinstance(n.value, str) and "." in n.value and n.value in known}


def static_imports(tree: ast.AST, package: str, known: set[str]) -> set[str]:
    """``import``/``from ... import`` targets (``from pkg import module`` is the module)."""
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
        found |= {t for t in (resolve(t, known) for t in targets) if t}
    return found


def edges_of(name: str, path: Path, known: set[str]) -> dict[str, set[str]]:
    """What ``name`` depends on, by kind: "import", "string", "process"."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    kinds = {"import": static_imports(tree, package, known),
             "string": string_imports(tree, known), "process": process_starts(tree, known)}
    # importing a submodule runs its package's __init__ (not the reverse): no edge to a parent
    return {k: {t for t in ts if t != name and not name.startswith(t + ".")}
            for k, ts in kinds.items()}


def typed_graph(root: Path = ROOT, packages=tuple(ALLOWED)) -> dict[str, dict[str, set[str]]]:
    mods = modules(root, packages)
    return {name: edges_of(name, path, set(mods)) for name, path in mods.items()}


def graph(root: Path = ROOT, packages=tuple(ALLOWED), kinds=("import", "string")
          ) -> dict[str, set[str]]:
    """What each module pulls into its interpreter: imports and importlib strings."""
    return {n: set().union(*(ts[k] for k in kinds)) for n, ts in typed_graph(root, packages).items()}


def upward(typed: dict[str, dict[str, set[str]]], allowed=ALLOWED) -> list[str]:
    bad = []
    for name, kinds in typed.items():
        pkg = name.split(".")[0]
        for kind, targets in kinds.items():
            for t in sorted(targets):
                if t.split(".")[0] in allowed[pkg]:
                    continue
                if kind == "process" and (name, t) in UPWARD_STARTS:
                    continue
                bad.append(f"{name} -> {t} ({kind})")
    return bad


def test_no_upward_dependency():
    bad = upward(typed_graph())
    assert not bad, "upward dependencies:\n" + "\n".join(bad)


def test_the_one_upward_process_start_is_still_there():
    """The exemption names a start that exists, so it cannot outlive its reason."""
    typed = typed_graph()
    for name, target in UPWARD_STARTS:
        assert target in typed[name]["process"], (name, target)


def test_onboard_never_imports_sim():
    bad = [f"{n} -> {t}" for n, ts in graph(kinds=("import", "string", "process")).items()
           if n.startswith("onboard")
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
        for w in sorted(g.get(v, ())):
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


def test_no_dependency_cycle():
    found = cycles(graph())
    assert not found, "cycles:\n" + "\n".join(" <-> ".join(c) for c in found)


@pytest.mark.parametrize("g, expect", [
    ({"a": {"b"}, "b": {"a"}}, [["a", "b"]]),
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
])
def test_the_cycle_finder_finds_cycles(g, expect):
    assert cycles(g) == expect


PLANTED = {  # a lazy command parser and a command module that imports it back
    "pkg/__init__.py": "",
    "pkg/cli.py": 'import importlib\nCOMMANDS = {"go": "pkg.go"}\n'
                  "def build():\n    return importlib.import_module(COMMANDS['go'])\n",
    "pkg/go.py": "def register(sub):\n    from pkg.cli import build\n    return build\n",
    "pkg/__main__.py": "from pkg.cli import build\n",
    "pkg/spawn.py": 'import sys\nCMD = [sys.executable, "-m", "pkg", "go"]\n',
}


def plant(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    return tmp_path


def test_a_planted_importlib_cycle_is_found(tmp_path):
    root = plant(tmp_path, PLANTED)
    assert cycles(graph(root, ("pkg",))) == [["pkg.cli", "pkg.go"]]


def test_a_process_start_is_followed_but_makes_no_cycle(tmp_path):
    files = {**PLANTED, "pkg/go.py": "def register(sub):\n    import pkg.spawn\n",
             "pkg/__main__.py": "import pkg.cli\n"}
    root = plant(tmp_path, files)
    assert typed_graph(root, ("pkg",))["pkg.spawn"]["process"] == {"pkg.__main__"}
    assert cycles(graph(root, ("pkg",))) == []


def test_a_planted_upward_process_start_is_found(tmp_path):
    files = {"low/__init__.py": "", "low/run.py": 'CMD = ["python", "-m", "high", "x"]\n',
             "high/__init__.py": "", "high/__main__.py": ""}
    root = plant(tmp_path, files)
    typed = typed_graph(root, ("low", "high"))
    allowed = {"low": {"low"}, "high": {"high", "low"}}
    assert upward(typed, allowed) == ["low.run -> high.__main__ (process)"]
