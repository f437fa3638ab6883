#!/usr/bin/env python3
"""MISRA C:2012 check of the C firmware core (car_fw.c, car_e2e.c and the headers they include) with cppcheck's
misra addon: every finding must be a documented deviation (misra_deviations.txt), else the exit status is 1.

    python firmware_proto/c/tools/misra_check.py            # CI (needs cppcheck with its addons: apt cppcheck)

A deviation names the rule, the file, the scope (a function, or `file` for findings outside functions, or `*`
for the whole file), the number of findings it allows there (`*`: any, for generated code only) and the reason. Matching by scope and count,
not by line, keeps the list valid while the code around it moves; a new finding in a scope, or one more than
its count, fails. Entries that allow more than is found are reported (the list should shrink with the code).
The generated car.c is not checked (cantools' output); car.h, which the core includes, is.
"""
from __future__ import annotations

import re
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mutate import functions  # noqa: E402  (the same function parser as the mutation run)

C_DIR = Path(__file__).resolve().parent.parent
DEVIATIONS = Path(__file__).resolve().parent / "misra_deviations.txt"
SOURCES = ("car_fw.c", "car_e2e.c")
ANY = 10**9  # count `*`: any number (only for what a generator writes, e.g. car.h's macros)
FINDING = re.compile(r"^(?P<file>[^:]+):(?P<line>\d+):misra-c2012-(?P<rule>[\d.]+)$")


def findings() -> list[tuple[str, int, str]]:
    cppcheck = shutil.which("cppcheck")
    if cppcheck is None:
        raise SystemExit("misra_check.py: no cppcheck on PATH; expected Debian's cppcheck (apt-get install cppcheck)")
    done = subprocess.run([cppcheck, "--addon=misra", "--std=c99", "--quiet", "--error-exitcode=0",
                           "--template={file}:{line}:{id}", "-I.", *SOURCES], cwd=C_DIR, capture_output=True,
                          text=True)
    out = []
    for line in done.stderr.splitlines():
        m = FINDING.match(line.strip())
        if m:
            out.append((Path(m["file"]).name, int(m["line"]), m["rule"]))
        elif line.strip() and "misra" in line:
            raise SystemExit(f"misra_check.py: unexpected cppcheck output: {line.strip()}")
    if done.returncode != 0 or not out and "misra" not in done.stderr + done.stdout and done.stderr.strip():
        raise SystemExit(f"misra_check.py: cppcheck failed (exit {done.returncode}): {done.stderr.strip()[:500]}")
    return out


def scope_of(file: str, line: int, cache: dict[str, list[tuple[str, int, int]]]) -> str:
    if file not in cache:
        cache[file] = functions((C_DIR / file).read_text().split("\n"))
    for name, first, last in cache[file]:
        if first - 2 <= line - 1 <= last + 1:  # the signature line to the closing brace
            return name
    return "file"


def deviations() -> list[tuple[str, str, str, int, str]]:
    out = []
    for raw in DEVIATIONS.read_text().split("\n"):
        if not raw.strip() or raw.startswith("#"):
            continue
        parts = [p.strip() for p in raw.split("|", 4)]  # a reason may hold || itself
        if len(parts) != 5 or not (parts[3].isdigit() or parts[3] == "*") or not parts[4]:
            raise SystemExit(f"misra_check.py: {DEVIATIONS.name}: expected 'rule | file | scope | count | reason', "
                             f"got {raw!r}")
        out.append((parts[0], parts[1], parts[2], ANY if parts[3] == "*" else int(parts[3]), parts[4]))
    return out


def main() -> int:
    found = findings()
    cache: dict[str, list[tuple[str, int, int]]] = {}
    groups = Counter((rule, file, scope_of(file, line, cache)) for file, line, rule in found)
    allowed = {(rule, file, scope): count for rule, file, scope, count, _ in deviations()}
    bad, spare = [], []
    for (rule, file, scope), n in sorted(groups.items()):
        limit = allowed.get((rule, file, scope), allowed.get((rule, file, "*"), 0))
        if n > limit:
            lines = sorted(line for f, line, r in found if (r, f) == (rule, file) and scope_of(f, line, cache) == scope)
            bad.append(f"  rule {rule} in {file} ({scope}): {n} found, {limit} allowed (lines {lines})")
    for (rule, file, scope), limit in sorted(allowed.items()):
        n = (sum(v for (r, f, _), v in groups.items() if (r, f) == (rule, file)) if scope == "*"
             else groups.get((rule, file, scope), 0))
        if n < limit and limit != ANY:
            spare.append(f"  rule {rule} in {file} ({scope}): {limit} allowed, {n} found")
    by_rule = Counter(rule for _, _, rule in found)
    print(f"MISRA C:2012 (cppcheck misra addon) on {', '.join(SOURCES)}: {len(found)} findings, all rules: "
          + ", ".join(f"{r} x{n}" for r, n in sorted(by_rule.items(), key=lambda kv: -kv[1])))
    if spare:
        print("deviations allowing more than found (tighten misra_deviations.txt):\n" + "\n".join(spare))
    if bad:
        print("findings that are no documented deviation:\n" + "\n".join(bad))
        return 1
    print(f"every finding is a documented deviation ({len(allowed)} entries in {DEVIATIONS.name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
