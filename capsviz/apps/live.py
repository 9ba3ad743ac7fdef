"""Watch a bundled task run under CAPS, live, in the Rerun web viewer (served from the rerun-sdk wheel).

One gRPC server (a proxy that buffers everything for late viewers) is started once; every episode is its
own recording (application id ``capsviz``) streamed to it, and to a file in a timestamped run directory
under ``recordings/`` at the same time. With ``connect`` the episodes stream to a viewer the user already
runs instead, and nothing is served. Works with no display.
"""

from __future__ import annotations

import itertools
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote

from capsviz.caps import CapsConfig
from capsviz.runtime import run_episodes
from capsviz.runtime.events import EpisodeEnded, EpisodeStarted, Event, StepTaken


class Pacer:
    """A sink that sleeps so control steps advance no faster than real time (``control_dt`` each)."""

    def __init__(self) -> None:
        self._deadline = 0.0
        self._dt = 0.0

    def __call__(self, event: Event) -> None:
        if isinstance(event, EpisodeStarted):
            self._dt, self._deadline = event.control_dt, time.monotonic()
        elif isinstance(event, StepTaken):
            now = time.monotonic()
            self._deadline = max(self._deadline, now - self._dt) + self._dt
            if self._deadline > now:
                time.sleep(self._deadline - now)


@dataclass(frozen=True)
class LiveServers:
    """Where the live session can be watched."""

    grpc_url: str
    """``rerun+http://127.0.0.1:PORT/proxy`` (or the user's viewer with ``connect``)."""
    web_url: str | None
    """Web viewer page already pointed at ``grpc_url``; None with ``connect``."""
    host: Any
    """The recording stream that owns the gRPC server (keep it alive while serving)."""


def start_servers(web_port: int, grpc_port: int, blueprint: Any, *, bind_host: str = "127.0.0.1") -> LiveServers:
    """Start the gRPC proxy and the web viewer; returns their URLs."""
    import rerun as rr

    from capsviz.sinks import APPLICATION_ID

    # A stream that logs nothing (no properties either): it only owns the server, which outlives every episode.
    host = rr.RecordingStream(APPLICATION_ID, recording_id=f"capsviz-live-server-{uuid.uuid4().hex[:8]}", send_properties=False)
    host.send_recording_name("capsviz live server (no data; episodes are listed below it)")
    grpc_url = host.serve_grpc(grpc_port=grpc_port, default_blueprint=blueprint)
    rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc_url)
    return LiveServers(grpc_url, f"http://{bind_host}:{web_port}/?url={quote(grpc_url, safe='')}", host)


def live(
    task: str,
    policy: Any,  # CapsTokenPolicy
    config: CapsConfig,
    *,
    method: str = "caps",
    policy_name: str = "",
    episodes: int | None = None,
    first_seed: int = 0,
    connect: str | None = None,
    web_port: int = 9090,
    grpc_port: int = 9876,
    record_dir: Path | None = Path("recordings"),
    fast: bool = False,
    exit_when_done: bool = False,
    lookahead: bool = True,
    print_fn: Callable[[str], None] = print,
) -> int:
    """Run episodes (seeds ``first_seed``, +1, ... until ``episodes`` or Ctrl-C) and stream them live.

    Returns the number of finished episodes. Ctrl-C (KeyboardInterrupt) finalises the open recording and
    propagates to the caller.
    """
    import rerun as rr

    from capsviz.sinks import APPLICATION_ID, RerunSink, build_blueprint

    blueprint = build_blueprint()
    servers = None
    if connect:
        target = connect
    else:
        servers = start_servers(web_port, grpc_port, blueprint)
        target = servers.grpc_url
        print_fn(f"Rerun web viewer: {servers.web_url}")
        print_fn(f"gRPC stream:      {servers.grpc_url}  (native viewer: rerun '{servers.grpc_url}')")
        print_fn("note: rerun-sdk 0.41's servers listen on every network interface (it has no bind option), "
                 "so anyone who can reach this machine can watch; use --connect to stream to your own viewer")
        print_fn("in the viewer, pick an episode under Sources (the 'capsviz live server' entry holds no data)")
    run_dir = None
    if record_dir is not None:
        run_dir = record_dir / f"live-{datetime.now():%Y%m%d-%H%M%S}"
        run_dir.mkdir(parents=True, exist_ok=False)
        print_fn(f"recording to:     {run_dir}/")
    else:
        print_fn("recording to:     (off)")
    sys.stdout.flush()

    def open_recording(e: EpisodeStarted) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=str(uuid.uuid4()))
        sinks: list[Any] = [rr.GrpcSink(target)]
        if run_dir is not None:
            sinks.append(rr.FileSink(str(run_dir / f"episode_{e.seed:04d}.rrd")))
        rec.set_sinks(*sinks, default_blueprint=blueprint)
        return rec

    sink = RerunSink(open_recording, flush_steps=20, flush_seconds=0.25, background_flush=True,
                     properties={"mode": "live"})  # fmt: skip
    finished = 0

    def report(event: Event) -> None:
        nonlocal finished
        if isinstance(event, EpisodeEnded):
            finished += 1
            print_fn(f"episode seed {event.seed}: {'success' if event.success else 'failure'} after {event.steps} steps, "
                     f"{event.gated_chunks}/{event.chunks} chunks gated")  # fmt: skip
            sys.stdout.flush()

    sinks: list[Callable[[Event], None]] = [sink, report]
    if not fast:
        sinks.append(Pacer())
    seeds: Iterator[int] = iter(range(first_seed, first_seed + episodes)) if episodes else itertools.count(first_seed)
    try:
        for seed in seeds:  # one episode per call: the seeds may never end
            run_episodes(task, policy, config, [seed], sinks=sinks, method=method, policy_name=policy_name,
                         batch_size=1, lookahead=lookahead)  # fmt: skip
        sink.close("run ended")
        if servers is not None and not exit_when_done:
            print_fn(f"done: {finished} episode(s); still serving {servers.web_url} (Ctrl-C to stop)")
            sys.stdout.flush()
            while True:
                time.sleep(3600)
    finally:
        sink.close("interrupted")
        if servers is not None:
            servers.host.flush()
    return finished
