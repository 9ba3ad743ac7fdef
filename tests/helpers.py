"""What several test modules share: free ports, waiting on a condition, headless Chromium, reading a
process's output, loading every core. Tests wait on conditions, never on fixed times."""

from __future__ import annotations

import contextlib
import os
import select
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
"""Debian's chromium, which Playwright drives (software WebGL through SwiftShader)."""
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-background-networking", "--disable-component-update", "--no-first-run", "--disable-sync"]  # fmt: skip


FAULT_LOAD = os.environ.get("CAPSVIZ_FAULT_LOAD", "0") not in ("", "0")
"""``CAPSVIZ_FAULT_LOAD=1``: the fault trials run beside a busy loop on every core (``cpu_load``)."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nobody listened on a moment ago."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def listening(port: int, host: str = "127.0.0.1") -> bool:
    """Whether something accepts TCP connections on ``host:port``."""
    with socket.socket() as sock:
        return sock.connect_ex((host, port)) == 0


def wait_for(condition: Callable[[], bool], timeout: float = 60.0, what: str = "condition", interval: float = 0.05) -> None:
    """Return as soon as ``condition()`` is true; fail after ``timeout`` seconds, naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def read_line_with(proc: subprocess.Popen, needle: str, timeout: float, seen: list[str], stderr: Path) -> str:
    """The first stdout line containing ``needle``; every line read is appended to ``seen``, and the error
    shows them with the tail of the process's ``stderr`` file."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.5)
        if ready:
            line = proc.stdout.readline()
            seen.append(line)
            if needle in line:
                return line
        assert proc.poll() is None, f"exited {proc.returncode}; stdout:\n{''.join(seen)}\nstderr:\n{stderr.read_text()[-3000:]}"
    raise AssertionError(f"no line with {needle!r} within {timeout} s; stdout:\n{''.join(seen)}\nstderr:\n{stderr.read_text()[-3000:]}")


@contextlib.contextmanager
def cpu_load(nice: int = 0, count: int | None = None) -> Iterator[None]:
    """A busy-loop process on every core (or ``count`` of them) for as long as the block runs, at niceness
    ``nice``: the niceness of the processes under test, so that they compete on equal terms. Only with
    ``FAULT_LOAD`` set (``make soak`` sets it, with repeated trials); ``make test`` runs each fault trial once on
    the machine as it is."""
    if not FAULT_LOAD:
        yield
        return
    # Each in a session of its own, as other users' jobs are: with the kernel's autogroup scheduling, spinners
    # sharing this process's session would share one group's CPU share, however many there are.
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=lambda: os.nice(nice), start_new_session=True)
                for _ in range(count if count is not None else os.cpu_count() or 2)]  # fmt: skip
    try:
        yield
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


def sweep(values: Sequence[Any]) -> list[Any]:
    """A parametrisation for both tiers: its first value runs in ``make test-fast``, the others (marked slow) in
    ``make test`` only, so the fast tier checks each property once and the full tier the whole sweep. A tuple
    value holds one argument per name."""
    import pytest

    return [v if i == 0 else pytest.param(*(v if isinstance(v, tuple) else (v,)), marks=pytest.mark.slow) for i, v in enumerate(values)]
