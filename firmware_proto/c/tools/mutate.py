#!/usr/bin/env python3
"""Mutation testing of the C firmware core: do the C-core tests notice a small wrong edit of a safety function?

    python firmware_proto/c/tools/mutate.py --list              # every mutant, one a line
    python firmware_proto/c/tools/mutate.py                     # all of them (about 30 min on one core)
    python firmware_proto/c/tools/mutate.py --sample 20 --min-score 97   # what CI runs (about 3.5 min)

Each mutant is one edit of car_fw.c or car_e2e.c inside a safety function (the inspection accessors left out):
a relational operator swapped (== !=, < <=, > >=), && and || swapped, + and - swapped, ++ and --, a condition
negated (if / while), an integer constant changed (N to N + 1, N to 0), true and false swapped, a statement
deleted. A copy of firmware_proto/c with the edit is built by the host build (cfirmware.build, through
$RIG_FIRMWARE_C_DIR) and the fast subset of the C-core tests runs against it (FAST: the edge tests, the
differential scenarios and seeded streams, the E2E receive machine's differential test), stopping at the first
failure. A mutant that does not compile with the host flags is stillborn (not counted); one the tests fail on
(or crash, or run past the timeout) is killed; one they pass is a survivor. The timeout is TIMEOUT_FACTOR times the
unmutated core's time on the same subset, measured first in the same run (30.5 s with one core of two kept busy:
92 s), so a survivor slowed down by a loaded machine is slowed down as much as that baseline and still not taken
for a hang; --timeout sets it in seconds instead. The tests run with plain asserts: a verdict needs pass or fail,
and pytest's explanation of a failed comparison of two long lists is a diff that can outlast the timeout (under
CI=true, where pytest does not truncate it). Mutants judged equivalent (no input can tell them from the original)
are listed with the reason in mutation_equivalent.txt and not run.

The score is killed / (killed + survived), printed with each survivor; --min-score makes the exit status 1
below it. A mutant is named by file, function, operator, the stripped source line and the occurrence in the
line, so the list of equivalents survives edits elsewhere in the file.
"""
from __future__ import annotations

import argparse
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

C_DIR = Path(__file__).resolve().parent.parent
ROOT = C_DIR.parent.parent
FILES = ("car_fw.c", "car_e2e.c")
EQUIVALENT = Path(__file__).resolve().parent / "mutation_equivalent.txt"
# inspection, not safety: a debugger's and the tests' read-outs
SKIP_FUNCTIONS = {"car_fw_state", "car_fw_token", "car_fw_sizeof", "car_fw_unknown", "car_fw_latched",
                  "car_fw_arm_refused", "car_fw_brake_score", "car_fw_send_errors"}
FAST = ("tests/firmware_proto/test_c_firmware.py::test_scenario_agrees_and_arms",
        "tests/firmware_proto/test_c_firmware.py::test_step_sends_each_frame_at_its_period_through_the_hal",
        "tests/firmware_proto/test_c_firmware.py::test_sent_frames_decode_and_clamp",
        "tests/firmware_proto/test_c_firmware.py::test_c_config_check_rejects_out_of_bounds",
        "tests/firmware_proto/test_c_firmware.py::test_error_budget_bound_in_c",
        "tests/firmware_proto/test_c_firmware.py::test_the_brake_watchdog_holds_across_the_hal_clock_wrap",
        "tests/firmware_proto/test_c_firmware.py::test_a_replayed_cycle_agrees_and_fails_safe",
        "tests/firmware_proto/test_codegen_c.py::test_c_receive_machine_agrees_with_python",
        "tests/firmware_proto/test_c_firmware.py::test_seeded_streams_agree_over_the_fault_matrix",
        "tests/firmware_proto/test_c_core_edges.py")
# The tests added for the mutation run run last, so the first failure tells whether the older differential
# tests alone would have killed a mutant: the report gives both scores from one run.
NEW_TESTS = "tests/firmware_proto/test_c_core_edges.py"
HOST_FLAGS = ("-std=c99", "-O0", "-fsyntax-only", "-Wall", "-Wextra", "-Werror", "-pedantic")


@dataclass(frozen=True)
class Mutant:
    file: str
    function: str
    line: int        # 0-based line index in the file
    operator: str
    start: int       # column span replaced in that line
    end: int
    replacement: str
    occurrence: int  # of this operator's match in the line

    def key(self, lines: list[str]) -> str:
        text = lines[self.line].strip()
        start = next(first for name, first, _ in functions(lines) if name == self.function)
        nth = sum(1 for n in range(start, self.line) if lines[n].strip() == text)  # the same line earlier
        return (f"{self.file}:{self.function}: {self.operator}#{self.occurrence}: {text}"
                + (f" (@{nth + 1})" if nth else ""))

    def apply(self, lines: list[str]) -> list[str]:
        out = list(lines)
        text = out[self.line]
        out[self.line] = text[:self.start] + self.replacement + text[self.end:]
        return out


def functions(lines: list[str]) -> list[tuple[str, int, int]]:
    """(name, first body line, last body line) of each function defined at column 0 (the core's style)."""
    out, i = [], 0
    while i < len(lines):
        m = re.match(r"^[A-Za-z_][\w \*]*?\b(\w+)\(", lines[i])
        if m and not lines[i].rstrip().endswith(";") and not lines[i].startswith(("typedef", "#")):
            j = i
            while j < len(lines) and lines[j].rstrip() != "{":
                if lines[j].rstrip().endswith(";"):
                    break
                j += 1
            if j < len(lines) and lines[j].rstrip() == "{":
                k = j + 1
                while k < len(lines) and lines[k].rstrip() != "}":
                    k += 1
                out.append((m.group(1), j + 1, k - 1))
                i = k
        i += 1
    return out


def code_part(text: str) -> str:
    """The line up to a // or /* comment (the core keeps comments at the ends of lines)."""
    cut = len(text)
    for mark in ("/*", "//"):
        p = text.find(mark)
        if p >= 0:
            cut = min(cut, p)
    return text[:cut]


OPERATORS = [  # (name, pattern, replacement)
    ("==", r"==", "!="), ("!=", r"!=", "=="),
    ("<=", r"<=", "<"), (">=", r">=", ">"),
    ("<", r"(?<![<\-])<(?![<=])", "<="), (">", r"(?<![>\-])>(?![>=])", ">="),
    ("&&", r"&&", "||"), ("||", r"\|\|", "&&"),
    ("+", r"(?<=\s)\+(?=\s)", "-"), ("-", r"(?<=\s)-(?=\s)", "+"),
    ("++", r"\+\+", "--"), ("--", r"--", "++"),
    ("true", r"\btrue\b", "false"), ("false", r"\bfalse\b", "true"),
]
DECLARATION = re.compile(r"^\s*(const\s+|static\s+)*(u?int\d*_t|int|bool|size_t|car_\w+_t|struct\s+\w+|rx_frame_t|"
                         r"uint8_t|uint16_t|uint32_t|uint64_t|int64_t|unsigned)\b")


def mutants_of(file: str, lines: list[str]) -> list[Mutant]:
    out: list[Mutant] = []
    for name, first, last in functions(lines):
        if name in SKIP_FUNCTIONS:
            continue
        skip = False
        for n in range(first, last + 1):
            text = lines[n]
            stripped = text.strip()
            if stripped.startswith("#"):
                skip = stripped.startswith("#ifdef CAR_FW_BROKEN") or (skip and not stripped.startswith("#endif"))
                continue
            if skip or stripped.startswith(("/*", "*", "//")) or not stripped:
                continue
            code = code_part(text)
            for op, pattern, repl in OPERATORS:
                for k, m in enumerate(re.finditer(pattern, code)):
                    out.append(Mutant(file, name, n, op, m.start(), m.end(), repl, k))
            for k, m in enumerate(re.finditer(r"(?<![\w.])(\d+)(u?)\b", code)):
                value = int(m.group(1))
                for new, op in ((value + 1, "const+1"), (0, "const=0")):
                    if new != value:
                        out.append(Mutant(file, name, n, op, m.start(), m.end(), f"{new}{m.group(2)}", k))
            for k, m in enumerate(re.finditer(r"\b(if|while)\s*\(", code)):
                close = _matching(code, m.end() - 1)
                if close is not None:
                    inner = code[m.end():close]
                    out.append(Mutant(file, name, n, "negate", m.end(), close, f"!({inner})", k))
            if (code.rstrip().endswith(";") and not DECLARATION.match(code) and not stripped.startswith("for")
                    and _statement_start(lines, n)):
                body = code.rstrip()
                lead = len(body) - len(body.lstrip())
                out.append(Mutant(file, name, n, "delete", lead, len(body), ";", 0))
    return out


def _matching(code: str, open_at: int) -> int | None:
    depth = 0
    for i in range(open_at, len(code)):
        depth += {"(": 1, ")": -1}.get(code[i], 0)
        if depth == 0:
            return i
    return None


def _statement_start(lines: list[str], n: int) -> bool:
    """The statement starts on line n: the previous code line ended one (;, { or }) or was a case label."""
    for p in range(n - 1, -1, -1):
        prev = code_part(lines[p]).rstrip()
        if prev.strip():
            return prev.endswith((";", "{", "}", ":")) or prev.strip().startswith("#")
    return True


def all_mutants() -> tuple[list[Mutant], dict[str, list[str]]]:
    sources = {f: (C_DIR / f).read_text().split("\n") for f in FILES}
    return [m for f in FILES for m in mutants_of(f, sources[f])], sources


def equivalents() -> dict[str, str]:
    out = {}
    for raw in EQUIVALENT.read_text().split("\n"):
        if raw.strip() and not raw.startswith("#"):
            key, _, reason = raw.partition(" -- ")
            out[key.strip()] = reason.strip()
    return out


def compiles(path: Path, include: Path) -> bool:
    cc = os.environ.get("CC") or shutil.which("cc") or "gcc"
    return subprocess.run([cc, *HOST_FLAGS, f"-I{include}", str(path)], capture_output=True).returncode == 0


TIMEOUT_FACTOR = 3.0  # a mutant's timeout: this many times the unmutated core's time on the subset
MIN_TIMEOUT_S = 60.0
BASELINE_TIMEOUT_S = 180.0  # the unmutated run's timeout is 5 times this

# the test file that failed, from pytest's summary or faulthandler's traceback (tests/<package>/test_*.py)
KILLER = re.compile(r"(?:FAILED |ERROR |File \"[^\"]*/)(tests/(?:\w+/)*test_\w+\.py)")


def run_tests(c_copy: Path, cache: Path, timeout_s: float, tests: tuple[str, ...]) -> tuple[str, float, str]:
    env = dict(os.environ, RIG_FIRMWARE_C_DIR=str(c_copy), RIG_FIRMWARE_CACHE=str(cache), PYTHONPATH=str(ROOT),
               PYTHONDONTWRITEBYTECODE="1")
    # --assert=plain: see the module docstring (a verdict needs pass or fail, not pytest's diff)
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "--assert=plain", "-p", "no:cacheprovider", "-p", "no:randomly",
           *tests]
    t0 = time.monotonic()
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            rc = proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            return "killed (timeout)", time.monotonic() - t0, "timeout"
        out.seek(0)
        found = KILLER.findall(out.read())
    elapsed = time.monotonic() - t0
    killer = found[-1] if found else "crash"  # faulthandler's traceback or the summary names the test file
    if rc == 0:
        return "survived", elapsed, ""
    if rc in (2, 3, 4, 5):
        return f"error (pytest exit {rc})", elapsed, ""
    return "killed", elapsed, killer


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--list", action="store_true", help="print every mutant's name and exit")
    ap.add_argument("--sample", type=int, default=0, help="run this many mutants drawn at random (0: all)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the sample")
    ap.add_argument("--min-score", type=float, default=0.0, help="exit 1 if the score (%%) is below this")
    ap.add_argument("--timeout", type=float, default=0.0,
                    help=f"seconds per mutant before it counts as killed (0: {TIMEOUT_FACTOR:g} x the unmutated "
                         f"core's time, at least {MIN_TIMEOUT_S:g} s)")
    ap.add_argument("--only", default="", help="run only mutants whose name contains this text")
    ap.add_argument("--keys-from", type=Path, help="run only the mutants named in this file (one a line, as "
                                                   "--list or a run's report prints them)")
    ap.add_argument("--without", action="append", default=[],
                    help="leave this test (a FAST entry) out: the score of a smaller suite on the same mutants")
    args = ap.parse_args(argv)

    mutants, sources = all_mutants()
    eq = equivalents()
    keys = {m: m.key(sources[m.file]) for m in mutants}
    if len(set(keys.values())) != len(keys):
        raise SystemExit("mutate.py: two mutants share a name")
    if args.list:
        for m in mutants:
            print(keys[m] + (" [equivalent]" if keys[m] in eq else "") + f"  -> {m.replacement!r}")
        return 0
    stale = sorted(set(eq) - set(keys.values()))
    if stale:
        print(f"mutate.py: {len(stale)} listed equivalents match no mutant (the source changed): {stale[:3]}",
              file=sys.stderr)
    todo = [m for m in mutants if args.only in keys[m]]
    if args.keys_from is not None:
        wanted = args.keys_from.read_text()
        todo = [m for m in todo if keys[m] in wanted]
    if args.sample:
        # a seeded order over all mutants, then the first `sample` that are not judged equivalent: judging one
        # more mutant equivalent leaves the rest of the sample as it was
        order = random.Random(args.seed).sample(todo, len(todo))
        todo = [m for m in order if keys[m] not in eq][:args.sample]
    else:
        todo = [m for m in todo if keys[m] not in eq]
    print(f"mutate.py: {len(mutants)} mutants in {', '.join(FILES)}, {len(eq)} judged equivalent, running "
          f"{len(todo)}", flush=True)
    work = Path(tempfile.mkdtemp(prefix="carfw-mutate-"))
    try:
        c_copy, cache = work / "c", work / "cache"
        shutil.copytree(C_DIR, c_copy, ignore=shutil.ignore_patterns("tools", "board"))
        tests = tuple(t for t in FAST if t not in args.without)
        # a loaded machine: generous (it timed out at two fixed mutant timeouts of 180 s with load 20)
        verdict, elapsed, _ = run_tests(c_copy, cache, 5 * (args.timeout or BASELINE_TIMEOUT_S), tests)
        if verdict != "survived":
            print(f"mutate.py: the unmutated core fails the fast subset ({verdict}); nothing measured",
                  file=sys.stderr)
            return 2
        timeout_s = args.timeout or max(MIN_TIMEOUT_S, TIMEOUT_FACTOR * elapsed)
        print(f"unmutated: passes the fast subset in {elapsed:.1f} s; a mutant's timeout {timeout_s:.0f} s", flush=True)
        tally: dict[str, int] = {}
        only_new = 0  # killed, but only by NEW_TESTS
        survivors = []
        t_all = time.monotonic()
        for i, m in enumerate(todo, 1):
            mutated = m.apply(sources[m.file])
            (c_copy / m.file).write_text("\n".join(mutated))
            killer = ""
            if not compiles(c_copy / m.file, c_copy):
                verdict, elapsed = "stillborn", 0.0
            else:
                verdict, elapsed, killer = run_tests(c_copy, cache, timeout_s, tests)
            only_new += killer == NEW_TESTS
            (c_copy / m.file).write_text("\n".join(sources[m.file]))
            shutil.rmtree(cache, ignore_errors=True)
            tally[verdict.split(" ")[0]] = tally.get(verdict.split(" ")[0], 0) + 1
            if verdict in ("survived",) or verdict.startswith("error"):
                survivors.append((keys[m], m.replacement, verdict))
            by = f" by {killer}" if killer else ""
            print(f"[{i}/{len(todo)}] {verdict + by:50s} {elapsed:5.1f} s  {keys[m]}  -> {m.replacement!r}",
                  flush=True)
        killed, survived = tally.get("killed", 0), tally.get("survived", 0)
        judged = killed + survived
        score = 100.0 * killed / judged if judged else 100.0
        print(f"mutation score: {killed} of {judged} non-equivalent mutants killed ({score:.1f} %); "
              f"{tally.get('stillborn', 0)} stillborn, {tally.get('error', 0)} errors, {len(eq)} judged equivalent "
              f"(not run); {time.monotonic() - t_all:.0f} s")
        if NEW_TESTS in tests and judged:
            old = killed - only_new
            print(f"without {NEW_TESTS} (same mutants, same run): {old} of {judged} killed "
                  f"({100.0 * old / judged:.1f} %); {only_new} killed only by it")
        for key, repl, verdict in survivors:
            print(f"  {verdict}: {key}  -> {repl!r}")
        if tally.get("error", 0):
            return 2
        return 1 if score < args.min_score else 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
