"""``capsviz live``'s servers: every one (viser, Rerun's gRPC server, Rerun's web viewer) listens on 127.0.0.1
only unless ``--host`` says otherwise, at the URLs it prints; and a ``live`` started in the background by a
script (SIGINT ignored by inheritance) still stops cleanly on SIGINT."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from helpers import free_port, read_line_with

pytestmark = pytest.mark.slow  # the live demo's servers: `make test` only

CAPSVIZ = [sys.executable, "-m", "capsviz"]


def listeners(port: int) -> set[str]:
    """The local addresses (hex, as /proc/net/tcp{,6} write them) of the sockets listening on ``port``."""
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            address, hex_port = fields[1].rsplit(":", 1)
            if fields[3] == "0A" and int(hex_port, 16) == port:  # 0A: LISTEN
                found.add(address)
    return found


LOOPBACK_V4 = "0100007F"  # 127.0.0.1, little-endian hex


def test_live_binds_every_server_to_loopback_and_stops_on_sigint_when_started_in_the_background(tmp_path: Path) -> None:
    web, grpc, viser = free_port(), free_port(), free_port()
    stderr = tmp_path / "stderr.txt"

    def ignore_sigint() -> None:  # what a shell does to a job it starts with '&'
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    with stderr.open("w") as err:
        proc = subprocess.Popen([*CAPSVIZ, "live", "--fast", "--episodes", "1", "--gamma", "1.0", "--web-port", str(web),
                                 "--grpc-port", str(grpc), "--viser-port", str(viser), "--record-dir", str(tmp_path / "rec")],
                                stdout=subprocess.PIPE, stderr=err, text=True, preexec_fn=ignore_sigint)  # fmt: skip
    seen: list[str] = []
    try:
        viewer = read_line_with(proc, "Rerun web viewer:", 240, seen, stderr)
        read_line_with(proc, "episode 0 seed 0", 240, seen, stderr)
        assert f"http://127.0.0.1:{web}/" in viewer and f"127.0.0.1%3A{grpc}" in viewer
        for port in (web, grpc, viser):
            assert listeners(port) == {LOOPBACK_V4}, f"port {port} listens on {listeners(port)}; stdout:\n{''.join(seen)}"
        assert "warning" not in "".join(seen), "no exposure warning on loopback"
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, stderr.read_text()[-2000:]
    assert "capsviz live: stopped; recordings finalised" in stderr.read_text()
    deadline = time.monotonic() + 30
    while any(listeners(p) for p in (web, grpc, viser)) and time.monotonic() < deadline:
        time.sleep(0.1)  # the web viewer child exits after capsviz stops it
    assert not any(listeners(p) for p in (web, grpc, viser)), "a server outlived capsviz live"


def _has_default_route() -> bool:
    """This machine routes traffic off itself (an IPv4 default route in /proc/net/route)."""
    return any(line.split()[1] == "00000000" for line in Path("/proc/net/route").read_text().splitlines()[1:])


def test_with_a_wildcard_host_the_links_name_an_address_other_machines_reach_and_a_given_address_as_given() -> None:
    """``--host 0.0.0.0``: the gRPC URL inside the web viewer's link (and the link itself) names this machine's
    network address, not 127.0.0.1 (which would send a browser on another machine to itself); an address the
    user gave is used as given. Both answer at those addresses."""
    import socket
    from urllib.parse import quote

    from capsviz.apps.live import start_servers
    from capsviz.apps.rerun_web import reachable_address
    from capsviz.sinks import build_blueprint

    address = reachable_address()
    if _has_default_route():
        assert not address.startswith("127."), f"a machine with a network got {address}"
    for bind, shown in (("0.0.0.0", address), (address, address)):
        web, grpc = free_port(), free_port()
        servers = start_servers(web, grpc, build_blueprint(), bind_host=bind)
        try:
            assert servers.grpc_url == f"rerun+http://{shown}:{grpc}/proxy"
            assert servers.web_url == f"http://{shown}:{web}/?url={quote(servers.grpc_url, safe='')}"
            for port in (web, grpc):
                with socket.create_connection((shown, port), timeout=10):
                    pass  # reachable at the address the links name
        finally:
            servers.stop()
