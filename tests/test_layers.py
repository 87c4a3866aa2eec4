"""The packages stay layers: a walk of every import (ast, nothing is imported or run).

``firmware_py`` < ``bus`` < ``sitl`` < ``tools``: a module may import its own layer or a lower
one, never a higher one. Inside ``tools`` the same holds for its roles: the small contracts
< the process roles < the launcher < the CLI commands. Imports inside functions count as
well as those at the top (a lazy import is still a dependency). Any cycle between modules
fails, within a layer too.
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("firmware_py", "bus", "sitl", "tools")
# tools/, by role (README, "Layout"): each module's rank; a module may import only its rank
# or lower ones.
TOOLS = {
    # contracts and helpers: import nothing else in tools
    "common": 0,
    "supervise": 0,
    "fastpath": 0,
    "lockstep_inbox": 0,
    "figures": 0,
    # process roles: plant, leader, agent, agent host, vehicle agent, recorder, viewer, bench
    # workers
    "processes": 1,
    "hosts": 1,
    "vehicles": 1,
    "record": 1,
    "view": 1,
    "bench_workers": 1,
    # the launcher and its supervision
    "run": 2,
    # thin CLI commands
    "cli": 3,
    "sim": 3,
    "agent": 3,
    "plant": 3,
    "leader": 3,
    "vehicle": 3,
    "sweep": 3,
    "bench": 3,
    "bench_ardupilot": 3,
    "certs": 3,
    "demo": 3,
    "report": 3,
}
TOOLS_ROLES = ("contracts", "roles", "launcher", "commands")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, name: str) -> set[str]:
    """Every project module ``path`` imports (absolute, relative, top level or in a body)."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                prefix = ".".join([*base, node.module] if node.module else base)
            else:
                prefix = node.module or ""
            found.add(prefix)
            found.update(f"{prefix}.{alias.name}" for alias in node.names)
    return {m for m in found if m.split(".")[0] in PACKAGES}


def import_graph(root: Path = REPO) -> dict[str, set[str]]:
    files = [p for pkg in PACKAGES for p in sorted((root / pkg).rglob("*.py"))]
    modules = {module_name(p): p for p in files}
    graph = {}
    for name, path in modules.items():
        # ``from bus import keys`` names the module bus.keys; ``from bus.codec import X``
        # names bus.codec (X is not a module): keep what is a module.
        targets = {m for m in imports_of(path, name) if m in modules}
        graph[name] = targets - {name}
    return graph


def rank(module: str) -> tuple[int, int]:
    parts = module.split(".")
    layer = PACKAGES.index(parts[0])
    if parts[0] == "tools" and len(parts) > 1:
        return layer, TOOLS[parts[1]]
    return layer, 0


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    out = []
    for src, targets in sorted(graph.items()):
        for dst in sorted(targets):
            if rank(dst) > rank(src):
                out.append(f"{src} imports {dst}")
    return out


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_every_tools_module_has_a_role():
    names = {p.stem for p in (REPO / "tools").glob("*.py") if p.stem != "__init__"}
    assert names == set(TOOLS), (sorted(names - set(TOOLS)), sorted(set(TOOLS) - names))


def test_no_lower_layer_imports_a_higher_one():
    assert layer_violations(import_graph()) == []


def test_no_import_cycles():
    assert cycles(import_graph()) == []


def test_the_walk_sees_relative_lazy_and_package_imports(tmp_path):
    # A back-import written the ways the project writes imports is found, and a cycle too.
    for pkg in PACKAGES:
        (tmp_path / pkg).mkdir()
        (tmp_path / pkg / "__init__.py").write_text("")
    (tmp_path / "bus" / "a.py").write_text("def f():\n    from sitl import b\n")
    (tmp_path / "sitl" / "b.py").write_text("from bus.a import f\n")
    (tmp_path / "tools" / "run.py").write_text("from .cli import main\n")
    (tmp_path / "tools" / "cli.py").write_text("from . import run\n")
    graph = {
        module_name_in(tmp_path, p): {m for m in imports_of(p, module_name_in(tmp_path, p))}
        for pkg in PACKAGES
        for p in (tmp_path / pkg).glob("*.py")
    }
    graph = {k: {m for m in v if m in graph} - {k} for k, v in graph.items()}
    assert "bus.a imports sitl.b" in layer_violations(graph)
    assert "tools.run imports tools.cli" in layer_violations(graph)
    assert ["bus.a", "sitl.b"] in cycles(graph)
    assert ["tools.cli", "tools.run"] in cycles(graph)


def module_name_in(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)
