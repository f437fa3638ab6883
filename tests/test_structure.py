"""The package's import graph: no circles between modules, and the packages stacked in layers.

Every import counts, also one inside a function (a lazy import is still a dependency) and a relative one
(`from .maneuvers import Maneuver`, resolved against the importing module's package)."""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("rig", "firmware_proto", "sim", "validation", "runformat", "rollover")


def module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_module(node: ast.ImportFrom, package: str) -> str:
    """The absolute name of the module a `from ... import` reads; a relative one goes up level-1 packages."""
    if node.level == 0:
        return node.module
    base = ".".join(package.split(".")[:len(package.split(".")) - (node.level - 1)])
    return f"{base}.{node.module}" if node.module else base


def import_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports (anywhere in its source)."""
    files = {module_name(p): p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py")}
    graph = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                module = imported_module(node, package)
                targets = [module] + [f"{module}.{a.name}" for a in node.names]
            deps |= {t for t in targets if t in files and t != name}
        graph[name] = deps
    return graph


def responsibility_graph() -> dict[str, set[str]]:
    """import_graph without a package's __init__ importing its own modules (no circle of responsibilities)."""
    return {m: {d for d in deps if not d.startswith(m + ".")} for m, deps in import_graph().items()}


# The layers: each package (rig by subpackage) and the packages it may import. Bottom to top: the error
# base; the run format and the vehicle model; the car's side of the wire; validation; the controller;
# the rig on the bus and the studies in simulation, side by side; campaigns on the car (each run built by the
# rig's rig.hil.runspec); the CLI.
ALLOWED = {
    "rollover": set(),
    "runformat": {"rollover"},
    "sim": {"rollover"},
    "firmware_proto": {"rollover", "sim"},
    "validation": {"rollover", "runformat", "sim", "firmware_proto"},
    "rig.control": {"rollover", "sim", "firmware_proto"},
    "rig.hil": {"rollover", "runformat", "sim", "firmware_proto", "validation", "rig.control"},
    "rig.studies": {"rollover", "runformat", "sim", "firmware_proto", "rig.control"},
    "rig.campaign": {"rollover", "runformat", "sim", "firmware_proto", "validation", "rig.control", "rig.hil",
                     "rig.studies"},
    "rig.cli": {"rollover", "runformat", "sim", "firmware_proto", "validation", "rig.control", "rig.hil",
                "rig.studies", "rig.campaign"},
}


def layer(module: str) -> str:
    """The ALLOWED key a module belongs to: its rig subpackage, or its top-level package."""
    parts = module.split(".")
    return ".".join(parts[:2]) if parts[0] == "rig" and len(parts) > 1 else parts[0]


def layer_violations(graph: dict[str, set[str]]) -> dict[str, list[str]]:
    """module -> the imports its layer is not allowed (a module of its own layer is always allowed)."""
    out = {}
    for m, deps in graph.items():
        bad = sorted(d for d in deps if layer(d) != layer(m) and layer(d) not in ALLOWED.get(layer(m), set()))
        if bad:
            out[m] = bad
    return out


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


@pytest.mark.slow
def test_cycle_finder_finds_a_planted_circle():
    graph = import_graph()
    graph["rig.hil.record_writer"] = graph["rig.hil.record_writer"] | {"rig.hil.telemetry"}
    graph["rig.hil.telemetry"] = graph["rig.hil.telemetry"] | {"rig.hil.record_writer"}  # the circle this module guards against
    assert ["rig.hil.record_writer", "rig.hil.telemetry"] in cycles(graph)


@pytest.mark.slow
def test_cycle_finder_sees_relative_imports():
    # sim.simulate reads sim.maneuvers by a relative import; sim.catalog, above both, is what simulates SIS
    graph = responsibility_graph()
    assert "sim.maneuvers" in graph["sim.simulate"]
    graph["sim.maneuvers"] = graph["sim.maneuvers"] | {"sim.simulate"}  # the circle delta_0.3g once made
    assert ["sim.maneuvers", "sim.simulate"] in cycles(graph)


def test_no_import_circles():
    assert cycles(responsibility_graph()) == []


def test_library_modules_do_not_import_the_cli():
    offenders = {m: sorted(d for d in deps if d.startswith("rig.cli")) for m, deps in import_graph().items()
                 if not m.startswith("rig.cli")}
    assert {m: d for m, d in offenders.items() if d} == {}


def test_every_module_has_a_layer():
    # "rig" alone is the namespace's empty __init__
    assert sorted({layer(m) for m in import_graph()} - set(ALLOWED) - {"rig"}) == []


@pytest.mark.slow
def test_layer_check_finds_a_planted_upward_import():
    graph = import_graph()
    graph["rig.control.tuning"] = graph["rig.control.tuning"] | {"rig.studies.sil"}  # control reading a study
    graph["rig.hil.loop"] = graph["rig.hil.loop"] | {"rig.campaign.campaign"}
    assert layer_violations(graph) == {"rig.control.tuning": ["rig.studies.sil"],
                                       "rig.hil.loop": ["rig.campaign.campaign"]}


def test_packages_import_only_the_layers_below():
    assert layer_violations(import_graph()) == {}
