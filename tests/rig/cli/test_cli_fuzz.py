"""A hypothesis fuzz pass over the `rig` argument parsers.

Any argv made of a subcommand's own options with hostile values (nan, inf, 1e308, -0, 0x10, text, huge
integers) must end in one of two ways: argparse refuses it with exit status 2 and one line on stderr, or
it parses, and then the checks that follow (rig run's build_spec, which reads every value but opens no
bus and writes nothing) either refuse it with an InputError or yield a run whose numbers are physical
(PHYSICAL below: finite, periods and timeouts between fractions of a millisecond and a minute, speeds
within what the car reports). test_the_property_catches_an_unbounded_option shows the property failing
for a rig whose --rate-hz was unbounded, as it was before.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import os

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import sim
from rig.cli import EXIT_INPUT, build_parser, one_line, run_cmd

NASTY = ["nan", "-nan", "inf", "-inf", "0", "-0", "-1", "1e-300", "1e300", "1e308", "1e-9", "1e9", "0x10", "1_000",
         "", " ", "abc", "1,5", "9" * 40, "-9" * 20, "0.5", "1", "2", "50", "100", "1000", "65536", "0x7ff:0x7ff",
         "7FF:7FF", "800:7FF", "a=1", "channel=x", "bitrate=5", "virtual", "virtual:x", "socketcan:vcan0", "x:"]
VALUES = st.one_of(st.sampled_from(NASTY), st.floats().map(repr), st.integers(-2**70, 2**70).map(str),
                   st.text(max_size=6))
PARSER = build_parser()
COMMANDS = PARSER.commands


def valued_options(command: str) -> list[str]:
    """The options of a subcommand that take one value (the numeric ones, paths and names)."""
    return [a.option_strings[-1] for a in COMMANDS[command]._actions
            if a.option_strings and a.nargs in (None, "+") and (a.type is not None or a.choices or a.nargs == "+"
                                                                 or a.dest in ("bus", "channel", "car"))]


def argv_for(command: str):
    return st.lists(st.tuples(st.sampled_from(valued_options(command)), VALUES), max_size=5).map(
        lambda pairs: [command, *(x for pair in pairs for x in (pair[0], pair[1]))])


def parse(argv: list[str]):
    """(namespace or None, stderr): argparse's answer, with its exit status checked."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            return PARSER.parse_args(argv), err.getvalue()
        except SystemExit as exc:
            assert exc.code == EXIT_INPUT, (argv, exc.code, err.getvalue())
    text = err.getvalue()
    assert len(text.strip().splitlines()) == 1 and "Traceback" not in text, (argv, text)
    return None, text


def physical(spec) -> list[str]:
    """What is unphysical about a run spec (empty when nothing is)."""
    problems = []
    loop, session = spec.loop, spec.session
    numbers = {**{f"loop.{k}": v for k, v in dataclasses.asdict(loop).items() if isinstance(v, (int, float))},
               **{f"session.{k}": v for k, v in dataclasses.asdict(session).items() if isinstance(v, (int, float))}}
    problems += [k for k, v in numbers.items() if not math.isfinite(v)]
    if not 2e-4 <= 1.0 / loop.rate_hz <= 0.2:
        problems.append(f"loop period {1.0 / loop.rate_hz!r} s")
    for name in ("car_lost_s", "shutdown_s", "batch_s"):
        if not 1e-3 <= getattr(loop, name) / loop.rate_scale <= 60.0:
            problems.append(f"loop.{name} stretched to {getattr(loop, name) / loop.rate_scale!r} s")
    if spec.maneuver is not None and not 0 < spec.maneuver.speed_mps <= 100.0:
        problems.append(f"entry speed {spec.maneuver.speed_mps!r} m/s")
    if spec.duration_s is not None and not 0 < spec.duration_s <= 3600:
        problems.append(f"duration {spec.duration_s!r} s")
    return problems


def check_run(argv: list[str]) -> list[str]:
    """argv parsed and built as `rig run` would (no bus opened); the unphysical things in the result."""
    args, _ = parse(argv)
    if args is None:
        return []
    try:
        spec = run_cmd.build_spec(args)
    except sim.InputError as exc:  # main() prints one_line(exc) (a path may hold a line break of its own)
        assert one_line(exc) and "\n" not in one_line(exc), str(exc)
        return []
    return physical(spec)


FUZZ = settings(max_examples=int(os.environ.get("RIG_FUZZ_EXAMPLES", "150")), deadline=None,
                suppress_health_check=[HealthCheck.too_slow])


@FUZZ
@given(argv=argv_for("run"))
def test_rig_run_options_never_make_an_unphysical_run(argv):
    assert check_run(argv) == [], argv


@pytest.mark.parametrize("command", ["sim", "sil"] + [pytest.param(c, marks=pytest.mark.slow)  # the other parsers slow
                                                      for c in ("tune", "emulate", "demo", "report", "identify")])
def test_every_parser_answers_hostile_values_with_status_2_or_a_namespace(command):
    @FUZZ
    @given(argv=argv_for(command))
    def check(argv):
        if command in ("report", "identify"):
            argv = [*argv, "some-run"]
        parse(argv)
    check()


def test_the_property_catches_an_unbounded_option(monkeypatch):
    """The broken variant: --rate-hz as a bare float and LoopConfig without its field checks (the rig
    before its bound) lets `--rate-hz 1e-9` through, and the property says so."""
    import rig.hil.loop
    action = next(a for a in COMMANDS["run"]._actions if "--rate-hz" in a.option_strings)
    monkeypatch.setattr(action, "type", float)
    monkeypatch.setattr(rig.hil.loop, "check_fields", lambda *a, **k: None)
    monkeypatch.setattr(rig.hil.loop.LoopConfig, "__post_init__", lambda self: None)
    assert any("period" in p for p in check_run(["run", "--rate-hz", "1e-9"]))
    monkeypatch.undo()
    assert check_run(["run", "--rate-hz", "1e-9"]) == []
