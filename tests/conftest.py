from __future__ import annotations

import os
from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small LeRobot dataset of 20 fork expert episodes, recorded once per test session."""
    from capsviz.data import record_demos

    return record_demos("fork", 20, tmp_path_factory.mktemp("demos") / "fork", seed=0, progress=False)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The modules with a slow or browser test first, those with the largest time budget (``pytest.mark.timeout``)
    first among them, each module's tests kept together and in order: the tiers run on two workers that take
    whole modules (``-n 2 --dist loadfile``), and a long module left for the end would leave one of them idle
    while it runs."""
    heavy = {item.path for item in items if item.get_closest_marker("slow") or item.get_closest_marker("browser")}
    budget: dict[object, float] = {}
    for item in items:
        marker = item.get_closest_marker("timeout")
        budget[item.path] = max(budget.get(item.path, 0.0), float(marker.args[0]) if marker and marker.args else 0.0)
    items.sort(key=lambda item: (item.path not in heavy, -budget[item.path]))


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    # The one chromium check of the suite: every browser test drives Debian's chromium (make test installs it).
    if item.get_closest_marker("browser") is not None:
        from helpers import CHROMIUM

        if not os.path.exists(CHROMIUM):
            pytest.skip("needs Debian's chromium (apt-get install -y chromium; make test installs it)")
