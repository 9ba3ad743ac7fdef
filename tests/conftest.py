from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small LeRobot dataset of 20 fork expert episodes, recorded once per test session."""
    from capsviz.data import record_demos

    return record_demos("fork", 20, tmp_path_factory.mktemp("demos") / "fork", seed=0, progress=False)


def pytest_configure(config: pytest.Config) -> None:
    # One torch thread: on a small machine with anything else running, threads contend badly, and the
    # suite's models are small.
    import torch

    torch.set_num_threads(1)
