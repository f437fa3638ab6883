"""The `rig` command line: one entry point, one module per subcommand.

Each module named in COMMANDS lives in this package and exposes
`register(subparsers)`, which adds its subcommand and sets `func` on the parser;
`func(args)` returns the process exit code.

Every answer is one of (EXIT_CODES, also in `rig --help`):
  0  done (for `run`, `demo`, `report`: the run completed, the report passed)
  1  a run that failed: started on good input and did not complete or pass (its message says why)
  2  bad input: one line on stderr naming the option, file or value and what was expected
  130  interrupted (Ctrl-C) before a run began; a run in progress stops, disarms and keeps its record
A bug (any other exception) keeps its traceback; `--debug` shows the traceback of 1 and 2 too (cantools' habit).
Library code logs through `logging`; the CLI installs the one handler, `-v`/`-q` choose the level.
"""
from __future__ import annotations

import argparse
import importlib
import contextlib
import logging
import signal
import sys
import threading
import traceback

from rollover.errors import InputError, ProjectError

COMMANDS = ("sim", "demo", "sil", "tune", "emulate", "check", "run", "campaign", "report", "identify", "car", "calibrate")
EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130
EPILOG = ("exit status: 0 done; 1 a run that failed (did not complete, or a report that did not pass); "
          "2 bad input (one line on stderr names the option or file, the value and what was expected); "
          "130 interrupted. --debug shows the traceback.")
LOGGERS = ("rig", "sim", "firmware_proto", "validation")  # the project's loggers (the -v/-q level applies to them)


class CliError(InputError):
    """A user-facing error found by the command line itself: printed without a traceback, exit code 2."""


class Parser(argparse.ArgumentParser):
    """argparse with a one-line error (the usage of `rig run` alone is 15 lines) and the exit status of rig."""

    def error(self, message: str):
        self.exit(EXIT_INPUT, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


def one_line(text: str) -> str:
    """text with its line breaks folded, so an error is one line on stderr."""
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


def _add_common(p: argparse.ArgumentParser, top: bool) -> None:
    """-v, -q, --debug, accepted before and after the subcommand (`rig -v run`, `rig run -v`)."""
    default = 0 if top else argparse.SUPPRESS
    g = p.add_argument_group("output")
    g.add_argument("-v", "--verbose", action="count", default=default, help="more log output (-vv: debug)")
    g.add_argument("-q", "--quiet", action="count", default=default, help="less log output (-qq: errors only)")
    g.add_argument("--debug", action="store_true", default=False if top else argparse.SUPPRESS,
                   help="show the traceback of an error")


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version
    try:
        return dist_version("rollover-hil-rig")
    except PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="rig", description="Rollover-prevention HIL rig: simulate, emulate, run, report.",
                    epilog=EPILOG)
    parser.add_argument("--version", action="version", version=f"rig {version()}")
    _add_common(parser, top=True)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=Parser)
    for name in COMMANDS:
        importlib.import_module(f"rig.cli.{name}_cmd").register(sub)
    parser.commands = sub.choices
    for p in sub.choices.values():
        p.epilog = p.epilog or EPILOG
        _add_common(p, top=False)
    return parser


def setup_logging(verbosity: int):
    """One stderr handler for the project's loggers: INFO by default, -v DEBUG, -q WARNING, -qq ERROR.

    Returns a function that puts the loggers back as they were (main() calls it on the way out, so an
    in-process caller, a test or a notebook, keeps its own logging)."""
    level = {-2: logging.ERROR, -1: logging.WARNING, 0: logging.INFO}.get(max(verbosity, -2), logging.DEBUG)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s" if verbosity <= 0 else "%(name)s: %(message)s"))
    saved = []
    for name in LOGGERS:
        log = logging.getLogger(name)
        saved.append((log, log.handlers[:], log.level, log.propagate))
        log.handlers[:] = [handler]
        log.setLevel(level)
        log.propagate = False

    def restore() -> None:
        for log, handlers, old_level, propagate in saved:
            log.handlers[:] = handlers
            log.setLevel(old_level)
            log.propagate = propagate
    return restore


@contextlib.contextmanager
def sigint_deferred():
    """Hold a Ctrl-C back while the subcommands import numpy, numba and scipy (0.5-1 s): numba's C
    extensions turn a KeyboardInterrupt in their init into an ImportError with a traceback. The held
    signal arrives as KeyboardInterrupt as soon as the imports are done, and main() answers it."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def caused_by_interrupt(exc: BaseException) -> bool:
    """True if a KeyboardInterrupt is in the exception's cause or context chain."""
    seen: set[int] = set()
    cur: BaseException | None = exc
    while cur is not None and id(cur) not in seen:
        if isinstance(cur, KeyboardInterrupt):
            return True
        seen.add(id(cur))
        cur = cur.__cause__ or cur.__context__
    return False


def main(argv: list[str] | None = None) -> int:
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    command = "rig"
    restore_logging = None
    try:
        with sigint_deferred():
            parser = build_parser()
        try:
            args, extra = parser.parse_known_args(argv)
            if extra:  # said by the subcommand's parser, so the message names it
                parser.commands[args.command].error(f"unrecognized arguments: {' '.join(extra)}")
        except SystemExit as exc:  # --help, --version, a usage error (already said on stderr): its status
            return exc.code if isinstance(exc.code, int) else EXIT_INPUT
        command = f"rig {args.command}"
        debug = args.debug
        restore_logging = setup_logging(args.verbose - args.quiet)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        print(f"{command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except ProjectError as exc:
        if debug:
            traceback.print_exc()
        code = EXIT_INPUT if isinstance(exc, InputError) else EXIT_FAILED
        kind = "error" if code == EXIT_INPUT else "failed"
        print(f"{command}: {kind}: {one_line(exc) or type(exc).__name__}", file=sys.stderr)
        return code
    except BrokenPipeError:  # `rig ... | head`: the reader left; nothing to say
        return EXIT_FAILED
    except Exception as exc:
        # a Ctrl-C that lands inside a compiled extension comes back wrapped: numba's dispatcher turns a
        # KeyboardInterrupt raised while it unpickles a cached function into a SystemError "returned a
        # result with an exception set" whose cause is the interrupt (seen in CI at 0.8 s into `rig sim`)
        if not caused_by_interrupt(exc):
            raise
        if debug:
            traceback.print_exc()
        print(f"{command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if restore_logging is not None:
            restore_logging()


if __name__ == "__main__":
    sys.exit(main())
