"""The fast subset (`pytest -m "not slow and not hil and not socketcan"`) leaves out every test that runs the
emulated car in real time: such a test carries the `hil` mark (or `socketcan`, run in the QEMU guest).

Read from the sources, not by running them: a test runs the car in real time when it, a fixture it takes or a
function it calls (of its own module, or one imported from a helper module in tests/) uses one of the real-time
runners of the emulated car, `rig.hil.harness`'s `emulated_car`, `process_car` and `run_with_car`, or
`firmware_proto.emulator.run`, unless it replaces the runner with a fake (`monkeypatch.setattr`). The rig's
command line reached through `main([...])` or a subprocess is not followed: those tests are marked by what the
command does (`rig check --emulate`, `rig calibrate imu --emulate`: docs/development.md)."""
from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path

TESTS = Path(__file__).resolve().parent
REAL_TIME = {"emulated_car", "process_car", "run_with_car"}  # rig.hil.harness's runners of the emulated car
EMULATOR = "firmware_proto.emulator"  # its `run`: the car's real-time loop
OUT_OF_FAST = {"hil", "socketcan"}


@dataclass
class Module:
    path: Path
    tree: ast.Module
    functions: dict[str, ast.FunctionDef] = field(default_factory=dict)
    imported: dict[str, tuple[str, str]] = field(default_factory=dict)  # local name -> (module, name)
    runners: set[str] = field(default_factory=set)  # local names that are a real-time runner
    real_time: set[str] = field(default_factory=set)  # its functions that reach one


def marks_of(decorators: list[ast.expr]) -> set[str]:
    """The `pytest.mark.X` names among decorators, or in a `pytestmark = ...` value (a mark or a list of them)."""
    found = set()
    for node in decorators:
        for sub in ast.walk(node):
            if isinstance(sub, ast.Attribute) and isinstance(sub.value, ast.Attribute) and sub.value.attr == "mark":
                found.add(sub.attr)
    return found


def module_marks(tree: ast.Module) -> set[str]:
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "pytestmark" for t in node.targets):
            return marks_of([node.value])
    return set()


def fakes_a_runner(node: ast.AST) -> bool:
    """A `monkeypatch.setattr(..., "emulated_car", Fake)` or `setattr(harness, "run_with_car", ...)`: the
    function replaces a runner, so it does not run it."""
    return any(isinstance(sub, ast.Call) and isinstance(sub.func, ast.Attribute) and sub.func.attr == "setattr"
               and any(isinstance(a, ast.Constant) and a.value in REAL_TIME | {"run"} for a in sub.args)
               for sub in ast.walk(node))


def names_used(node: ast.AST) -> set[str]:
    """Every name a function reads: plain names and attribute names (harness.emulated_car -> emulated_car)."""
    used = set()
    for sub in ast.walk(node):
        if isinstance(sub, ast.Name):
            used.add(sub.id)
        elif isinstance(sub, ast.Attribute):
            used.add(sub.attr)
    return used


def parse(path: Path, source: str | None = None) -> Module:
    tree = ast.parse(path.read_text(encoding="utf-8") if source is None else source)
    module = Module(path, tree)
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            module.functions[node.name] = node
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                local = alias.asname or alias.name
                module.imported[local] = (node.module, alias.name)
                if (node.module, alias.name) == (EMULATOR, "run") or alias.name in REAL_TIME:
                    module.runners.add(local)
    return module


def real_time_closure(modules: dict[str, Module]) -> None:
    """Mark, to a fixed point, every function that reaches a runner directly, through a function of its own
    module, a fixture it takes, or a function imported from another test module that does."""
    used = {(key, name): names_used(fn) | {a.arg for a in fn.args.args}
            for key, module in modules.items() for name, fn in module.functions.items() if not fakes_a_runner(fn)}
    changed = True
    while changed:
        changed = False
        for key, module in modules.items():
            imported = {local for local, (mod, orig) in module.imported.items()
                        if mod in modules and orig in modules[mod].real_time}
            reach = REAL_TIME | module.runners | module.real_time | imported
            for name in module.functions:
                if name not in module.real_time and (key, name) in used and used[key, name] & reach:
                    module.real_time.add(name)
                    changed = True


def suite_modules() -> dict[str, Module]:
    """The test modules that name a runner, and those importing from them (transitively); parsed, the others
    are not read further (parsing all of tests/ took seconds on a loaded machine)."""
    texts = {p.stem: (p, p.read_text(encoding="utf-8")) for p in TESTS.rglob("*.py")
             if p.relative_to(TESTS).parts[0] != "vcan"}
    words = REAL_TIME | {EMULATOR}
    keep = {stem for stem, (_, text) in texts.items() if any(w in text for w in words)}
    grown = True
    while grown:
        grown = False
        for stem, (_, text) in texts.items():
            if stem not in keep and any(f"import {k}" in text or f"from {k} import" in text for k in keep):
                keep.add(stem)
                grown = True
    return {stem: parse(path, text) for stem, (path, text) in texts.items() if stem in keep}


def unmarked_real_time_tests(modules: dict[str, Module]) -> list[str]:
    real_time_closure(modules)
    missing = []
    for module in modules.values():
        if not module.path.name.startswith("test_") or module_marks(module.tree) & OUT_OF_FAST:
            continue
        for name in sorted(module.real_time):
            fn = module.functions[name]
            if name.startswith("test_") and not marks_of(fn.decorator_list) & OUT_OF_FAST:
                missing.append(f"{module.path.relative_to(TESTS)}::{name}")
    return missing


def test_every_test_that_runs_the_emulated_car_in_real_time_is_out_of_the_fast_subset():
    assert unmarked_real_time_tests(suite_modules()) == [], "mark these @pytest.mark.hil (docs/development.md)"


def test_the_check_finds_an_unmarked_real_time_test_through_a_fixture_and_a_helper():
    """The broken variant: a module whose test reaches the car's real-time loop through a fixture and a helper,
    unmarked, is named; marked hil, it is not."""
    source = ('import pytest\nfrom rig.hil import harness\n\n'
              'def _drive(car):\n    with harness.emulated_car(car, None):\n        pass\n\n'
              '@pytest.fixture\ndef driven(car):\n    return _drive(car)\n\n'
              '{mark}def test_a(driven):\n    assert driven is None\n\n'
              'def test_b():\n    assert True\n')
    for mark, expected in (("", ["test_probe.py::test_a"]), ("@pytest.mark.hil\n", [])):
        probe = parse(TESTS / "test_probe.py", source.format(mark=mark))
        assert unmarked_real_time_tests({"test_probe": probe}) == expected
