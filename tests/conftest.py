"""Suite-wide options: long runs need --run-slow. Hardware tests (marked ``hardware``) run only
with ``--hil-port`` (or ``HIL_PORT``): the package's pytest plugin (:mod:`hil.pytest_plugin`)
skips them otherwise."""

from __future__ import annotations

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--run-slow", action="store_true", help="also run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    skip_slow = pytest.mark.skip(reason="slow: pass --run-slow to run")
    for item in items:
        if "slow" in item.keywords and not config.getoption("--run-slow"):
            item.add_marker(skip_slow)
