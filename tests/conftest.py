"""Shared pytest setup: tests marked `socketcan` run only where a SocketCAN interface is up."""
import functools
import os
import socket

import pytest

VCAN_HINT = "run them in the QEMU guest: make test-vcan (tests/vcan/README.md)"


def in_ci() -> bool:
    """True under CI (CI=true), where a missing prerequisite must fail, not skip."""
    return os.environ.get("CI", "").strip().lower() in {"1", "true", "yes"}


def socketcan_channel() -> str:
    """Name of the SocketCAN interface the tests use (VCAN_CHANNEL, default vcan0)."""
    return os.environ.get("VCAN_CHANNEL", "vcan0")


@functools.cache
def socketcan_unavailable(channel: str) -> str | None:
    """Why a raw CAN socket cannot be bound to `channel`, or None when it can."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN sockets"
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as sock:
            sock.bind((channel,))
    except OSError as exc:
        return f"no SocketCAN interface {channel!r} here ({exc.strerror or exc})"
    return None


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Skip (or under CI fail) a `socketcan` test when its interface is not up."""
    if item.get_closest_marker("socketcan") is None:
        return
    reason = socketcan_unavailable(socketcan_channel())
    if reason is None:
        return
    if in_ci():
        pytest.fail(f"CI must run SocketCAN tests, but {reason}; {VCAN_HINT}", pytrace=False)
    pytest.skip(f"{reason}; {VCAN_HINT}")


@pytest.fixture(scope="session")
def vcan_channel() -> str:
    """The SocketCAN interface for `socketcan` tests (checked up by the marker's setup)."""
    return socketcan_channel()


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call):
    """A failed `socketcan` test's report is printed at once, not at the end of the session: the guest
    suite runs under a time limit (tests/vcan-vm --timeout), and a later test that runs into it would
    otherwise take every failure's reason down with the guest."""
    report = yield
    if report.failed and item.get_closest_marker("socketcan") is not None:
        terminal = item.config.pluginmanager.get_plugin("terminalreporter")
        if terminal is not None:
            terminal.write_line("")
            terminal.write_sep("!", f"{item.nodeid} failed ({report.when}); the report now, in case the guest runs out of time")
            terminal.write_line(report.longreprtext)
            for name, content in report.sections:
                terminal.write_sep("-", name)
                terminal.write_line(content)
    return report
