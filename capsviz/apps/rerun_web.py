"""Rerun's web viewer, bound to one address: the native ``rerun`` binary of the rerun-sdk wheel, started as a
child process, serves the viewer's page (``--serve-web --bind HOST``) pointed at a gRPC server.

The SDK's ``serve_web_viewer`` has no bind address (it listens on every interface); the binary has one.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote


class WebViewerError(OSError):
    """The web viewer did not start; the message says why in one line."""


def rerun_executable() -> str | None:
    """The native ``rerun`` binary inside rerun-sdk's ``rerun_cli`` package (not its Python wrapper, so
    stopping it stops the server), else ``rerun`` on PATH."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).parent / "rerun"
        if exe.is_file():
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def listening(host: str, port: int) -> bool:
    """Something accepts TCP connections on ``host:port`` (the wildcard addresses: on this machine)."""
    target = "127.0.0.1" if host in ("0.0.0.0", "") else "::1" if host == "::" else host
    try:
        with socket.create_connection((target, port), timeout=0.5):
            return True
    except OSError:
        return False


WILDCARD_HOSTS = ("0.0.0.0", "", "::")
"""Bind addresses that listen on every interface."""


def url_host(host: str) -> str:
    """The host to put in a URL for a server bound to ``host``: the address given, or for a wildcard bind an
    address other machines reach this one at (``reachable_address``), since a link that says 127.0.0.1 sends
    a browser elsewhere to its own machine."""
    if host == "localhost":
        return "127.0.0.1"
    if host in WILDCARD_HOSTS:
        host = reachable_address(ipv6=host == "::")
    return f"[{host}]" if ":" in host else host


def reachable_address(*, ipv6: bool = False) -> str:
    """This machine's address on the interface its outgoing traffic leaves by (a connected UDP socket's local
    address: nothing is sent), else its host name's address, else loopback when it has no network."""
    family, probe, loopback = (socket.AF_INET6, "2001:db8::1", "::1") if ipv6 else (socket.AF_INET, "192.0.2.1", "127.0.0.1")
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as s:
            s.connect((probe, 9))
            address = s.getsockname()[0]
        if address not in ("0.0.0.0", "::"):
            return address
    except OSError:
        pass
    try:
        return str(socket.getaddrinfo(socket.gethostname(), None, family)[0][4][0])  # an IP address for AF_INET/AF_INET6
    except (OSError, IndexError):
        return loopback


@dataclass
class WebViewer:
    """A running web viewer page server; ``stop`` ends it."""

    process: subprocess.Popen
    url: str
    """The page, already pointed at the gRPC server it was started for."""

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def start_web_viewer(host: str, port: int, grpc_url: str, *, timeout: float = 30.0) -> WebViewer:
    """Serve Rerun's web viewer on ``host:port`` only, pointed at ``grpc_url``; returns once it answers.

    Raises:
        WebViewerError: no ``rerun`` binary, it exited (e.g. the port is busy), or it did not answer in ``timeout`` s.
    """
    exe = rerun_executable()
    if exe is None:
        raise WebViewerError("the rerun executable was not found (is rerun-sdk installed in this environment?)")
    cmd = [exe, "--serve-web", "--bind", host, "--web-viewer-port", str(port), "--hide-welcome-screen", grpc_url]
    env = os.environ | {"RUST_LOG": os.environ.get("RUST_LOG", "warn")}
    log = tempfile.TemporaryFile("w+")  # not a pipe: a long-running server's warnings would fill it and block it
    # In capsviz's process group, so that a signal to the group (Ctrl-C, a job scheduler's kill) ends it too.
    proc = subprocess.Popen(cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log)
    viewer = WebViewer(proc, f"http://{url_host(host)}:{port}/?url={quote(grpc_url, safe='')}")
    deadline = time.monotonic() + timeout
    while not listening(host, port):
        if proc.poll() is not None:
            log.seek(0)
            lines = log.read().strip().splitlines()
            raise WebViewerError(f"Rerun's web viewer did not start on {host}:{port}: "
                                 f"{lines[-1] if lines else f'exit code {proc.returncode}'}")  # fmt: skip
        if time.monotonic() > deadline:
            viewer.stop()
            raise WebViewerError(f"Rerun's web viewer did not answer on {host}:{port} within {timeout:g} s")
        time.sleep(0.05)
    return viewer
