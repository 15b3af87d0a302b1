"""A pytest plugin that runs the collected tests in reverse order: ``pytest -p tests.reverse_order``
(``PYTEST_REVERSE=1 bash scripts/test.sh``; ``.ci/run`` runs the suite this way).

A test that passes only after another one ran (a module fixture changed by an earlier test, a
file left behind) fails in one of the two orders.
"""

from __future__ import annotations

import pytest


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    items.reverse()


def pytest_report_header(config: pytest.Config) -> str:
    return "test order: reversed (tests.reverse_order)"
