"""Suite-wide options: long runs need --run-slow. Hardware tests (marked ``hardware``) run only
with ``--hil-port`` (or ``HIL_PORT``): the package's pytest plugin (:mod:`hil.pytest_plugin`)
skips them otherwise."""

from __future__ import annotations

import signal

import pytest


def pytest_configure(config: pytest.Config) -> None:
    # A suite started in the background by a script (`make test &`, nohup) inherits SIGINT
    # ignored, and so would every fkdrl process a test starts: Python keeps an inherited
    # ignore, so the tests that stop one with Ctrl-C's SIGINT would wait on a process that
    # cannot hear it. Handled here, SIGINT reaches those children at its default again.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-slow", action="store_true", help="also run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    skip_slow = pytest.mark.skip(reason="slow: pass --run-slow to run")
    for item in items:
        if "slow" in item.keywords and not config.getoption("--run-slow"):
            item.add_marker(skip_slow)
