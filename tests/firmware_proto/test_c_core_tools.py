"""The C core's verification tools (firmware_proto/c/tools): the MISRA deviation check fails on an undocumented
finding, and the mutation run's mutant names are unique and its list of equivalents matches mutants."""
from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

import pytest

from repo_paths import REPO

TOOLS = REPO / "firmware_proto" / "c" / "tools"
sys.path.insert(0, str(TOOLS))
import misra_check  # noqa: E402
import mutate  # noqa: E402


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("cppcheck") is None or importlib.util.find_spec("cppcheckdata") is None
                    and not Path("/usr/lib/x86_64-linux-gnu/cppcheck/addons/misra.py").exists(),
                    reason="no cppcheck with its misra addon (apt-get install cppcheck)")
def test_misra_check_passes_and_fails_on_an_undocumented_finding(tmp_path, monkeypatch, capsys):
    assert misra_check.main() == 0
    lines = misra_check.DEVIATIONS.read_text().split("\n")
    dropped = next(i for i, line in enumerate(lines) if line.startswith("15.5 | car_fw.c | rx_index |"))
    broken = tmp_path / "deviations.txt"
    broken.write_text("\n".join(lines[:dropped] + lines[dropped + 1:]))
    monkeypatch.setattr(misra_check, "DEVIATIONS", broken)
    assert misra_check.main() == 1
    assert "rule 15.5 in car_fw.c (rx_index): 5 found, 0 allowed" in capsys.readouterr().out


def test_mutants_are_named_uniquely_and_every_equivalent_is_one():
    mutants, sources = mutate.all_mutants()
    keys = {m.key(sources[m.file]) for m in mutants}
    assert len(keys) == len(mutants) > 500
    assert set(mutate.equivalents()) <= keys
    ops = {m.operator for m in mutants}
    assert {"==", "&&", "||", "negate", "const+1", "const=0", "delete", "+"} <= ops
    # a mutant applies exactly its edit
    m = next(m for m in mutants if m.operator == "&&" and m.function == "rx_ok")
    line = m.apply(sources[m.file])[m.line]
    assert "||" in line and "&&" not in line


def test_the_mutation_report_names_the_killing_test_file_of_every_fast_entry():
    """The report's killer (and the score without NEW_TESTS) comes from pytest's output: each FAST file,
    tests/<package>/test_*.py, is found in a failure summary and in a faulthandler traceback."""
    for entry in mutate.FAST:
        path = entry.split("::")[0]
        said = f"FAILED {entry}::x - AssertionError\n"
        assert mutate.KILLER.findall(said) == [path]
        assert mutate.KILLER.findall(f'  File "/tmp/ci/{path}", line 12 in test_x\n') == [path]
    assert mutate.KILLER.findall("1 failed in 3.2 s") == []
