"""The import graph of the project's packages: no cycle between modules, and each package imports only the
packages ARCHITECTURE.md allows (no departures: the command lines that combine packages are the top floor, branchpilot/).

Every ``import`` / ``from ... import`` is read from the source with ``ast`` (module level and inside
functions alike: a lazy import is still a dependency), nothing is executed, so this runs without torch.
"""
import ast
from pathlib import Path
from typing import Dict, List, Set

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("firmware_bridge", "inference", "models", "finetune", "sitl", "deploy", "bench", "branchpilot",
            "experiments")

# Which project packages each package may import (ARCHITECTURE.md, "Packages and what each may import").
ALLOWED = {
    "firmware_bridge": set(),
    "inference": {"firmware_bridge"},
    "deploy": {"firmware_bridge", "inference"},
    "models": {"firmware_bridge", "inference"},
    "sitl": {"firmware_bridge", "inference"},
    "finetune": {"firmware_bridge", "inference", "models"},
    "bench": set(PACKAGES) - {"bench", "branchpilot", "experiments"},
    # The top floor: the command lines that combine packages (drive --sim needs sitl, --check deploy).
    "branchpilot": set(PACKAGES) - {"branchpilot", "bench", "experiments"},
    # Research scripts and pipelines: they may run anything; nothing imports them.
    "experiments": set(PACKAGES) - {"experiments"},
}
# No departures: what combines packages lives on the top floor (branchpilot/), nothing reaches upwards.
LAZY_DEPARTURES: Set[tuple] = set()


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _imports(path: Path, name: str, modules: Set[str]) -> Set[str]:
    """Project modules ``path`` imports. ``from pkg import mod`` is an edge to ``pkg.mod`` where that is a
    module, else to ``pkg`` (a name defined there)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
    is_pkg = path.name == "__init__.py"
    out: Set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".")
                base = base[:len(base) - node.level + (1 if is_pkg else 0)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for a in node.names:
                sub = "%s.%s" % (mod, a.name)
                out.add(sub if sub in modules else mod)
    return {t for t in out if t in modules and t != name}


def import_graph() -> Dict[str, Set[str]]:
    files = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            files[_module_name(path)] = path
    modules = set(files)
    return {name: _imports(path, name, modules) for name, path in files.items()}


def cycles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """Strongly connected components of more than one module (Tarjan), each sorted."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on: Set[str] = set()
    out: List[List[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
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

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _package_of(module: str) -> str:
    return module.split(".")[0]


def test_no_import_cycle_between_modules():
    graph = import_graph()
    assert cycles(graph) == []


def test_packages_import_only_what_the_architecture_allows():
    bad = []
    for name, targets in import_graph().items():
        pkg = _package_of(name)
        for t in targets:
            tp = _package_of(t)
            if tp != pkg and tp not in ALLOWED[pkg] and (name, t) not in LAZY_DEPARTURES:
                bad.append("%s -> %s" % (name, t))
    assert bad == []


def test_the_cycle_finder_finds_a_cycle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_nothing_imports_the_top_floor():
    """branchpilot/ (the commands), experiments/ (research) and bench/ are imported by no package."""
    top = ("branchpilot", "experiments", "bench")
    bad = ["%s -> %s" % (n, t) for n, ts in import_graph().items() for t in ts
           if _package_of(t) in top and _package_of(n) != _package_of(t)]
    assert bad == []
