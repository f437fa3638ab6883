"""The package's import graph: no circles between modules, and no library module imports the CLI.

Every import counts, also one inside a function (a lazy import is still a dependency)."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rig", "firmware_proto", "sim", "validation", "runformat")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (anywhere in its source)."""
    files = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            deps |= {t for t in targets if t in files and t != name}
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every strongly connected component with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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

    for v in graph:
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_a_planted_circle():
    graph = import_graph()
    graph["rig.hil.record"] = graph["rig.hil.record"] | {"rig.hil.telemetry"}
    graph["rig.hil.telemetry"] = graph["rig.hil.telemetry"] | {"rig.hil.record"}  # the circle this module guards against
    assert ["rig.hil.record", "rig.hil.telemetry"] in cycles(graph)


def test_no_import_circles():
    # a package's __init__ importing its own modules is no circle of responsibilities
    graph = {m: {d for d in deps if not (m.count(".") == 0 and d.startswith(m + "."))} for m, deps in
             import_graph().items()}
    assert cycles(graph) == []


def test_library_modules_do_not_import_the_cli():
    offenders = {m: sorted(d for d in deps if d.startswith("rig.cli")) for m, deps in import_graph().items()
                 if not m.startswith("rig.cli")}
    assert {m: d for m, d in offenders.items() if d} == {}
