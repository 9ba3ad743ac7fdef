"""Watch a bundled task run under CAPS, live: the viser view with its controls and proposal review, and the
Rerun web viewer (served from the rerun-sdk wheel), both fed by the same trace events.

One gRPC server (a proxy that buffers everything for late viewers) is started once; every episode is its
own recording (application id ``capsviz``) streamed to it, and to a file in a timestamped run directory
under ``recordings/`` at the same time; with ``save`` the whole session also goes to one .rrd file
(``capsviz.apps.save``). With ``connect`` the episodes stream to a Rerun viewer the user already runs instead. Every server binds to 127.0.0.1 unless asked otherwise. Works with no display.
"""

from __future__ import annotations

import sys
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from capsviz.caps import CapsConfig
from capsviz.runtime.events import EpisodeEnded, EpisodeStarted, Event


@dataclass(frozen=True)
class LiveServers:
    """Where the live session can be watched."""

    grpc_url: str
    """``rerun+http://HOST:PORT/proxy`` (or the user's viewer with ``connect``)."""
    web_url: str | None
    """Web viewer page already pointed at ``grpc_url``; None with ``connect``."""
    host: Any
    """The recording stream that owns the gRPC server (keep it alive while serving)."""
    web_viewer: Any = None
    """The ``capsviz.apps.rerun_web.WebViewer`` serving the page (stopped by ``stop``)."""

    def stop(self) -> None:
        if self.web_viewer is not None:
            self.web_viewer.stop()
        self.host.flush()


def start_servers(web_port: int, grpc_port: int, blueprint: Any, *, bind_host: str = "127.0.0.1") -> LiveServers:
    """Start the gRPC proxy and the web viewer, both listening on ``bind_host`` only; returns their URLs.

    Raises:
        OSError: a server could not start (``WebViewerError`` for the web viewer).
    """
    import rerun as rr

    from capsviz.apps.rerun_web import start_web_viewer, url_host
    from capsviz.sinks import APPLICATION_ID

    # A stream that logs nothing (no properties either): it only owns the server, which outlives every episode.
    host = rr.RecordingStream(APPLICATION_ID, recording_id=f"capsviz-live-server-{uuid.uuid4().hex[:8]}", send_properties=False)
    host.send_recording_name("capsviz live server (no data; episodes are listed below it)")
    # GrpcServerSink takes a bind address (serve_grpc has none and listens on every interface).
    host.set_sinks(rr.GrpcServerSink(bind_ip=bind_host, port=grpc_port), default_blueprint=blueprint)
    grpc_url = f"rerun+http://{url_host(bind_host)}:{grpc_port}/proxy"
    viewer = start_web_viewer(bind_host, web_port, grpc_url)
    return LiveServers(grpc_url, viewer.url, host, viewer)


def episode_recording_id(run_tag: str, episode: int) -> str:
    """Recording id of one live episode: readable, and distinct across runs (``run_tag``) and episodes."""
    return f"capsviz-live-{run_tag}-episode-{episode:04d}"


@dataclass
class LiveApp:
    """A running live session and everything that shows it (built by ``start_live``, driven by ``run``)."""

    session: Any  # LiveSession
    view: Any  # TraceView
    controls: Any  # LiveControls
    server: Any  # viser.ViserServer
    sink: Any  # RerunSink
    rerun: LiveServers | None
    viser_url: str
    run_dir: Path | None
    saved: Any = None  # SessionFile
    """Keeps the ``save`` file holding every finished episode (None without ``save``)."""
    stopped: threading.Event = field(default_factory=threading.Event)
    """Set by ``stop`` (from any thread): ``run`` returns after the current step."""

    def stop(self) -> None:
        self.stopped.set()

    def run(self, *, exit_when_done: bool = False, print_fn: Callable[[str], None] = print) -> int:
        """Step the session (playing or as the controls ask) until Ctrl-C, or until every episode ran when
        ``exit_when_done``; returns the number of finished episodes. Finalises the recordings either way."""

        def on_idle() -> None:
            self.controls.refresh()
            if exit_when_done:
                return
            where = self.viser_url + (f" and {self.rerun.web_url}" if self.rerun is not None else "")
            print_fn(f"done: {len(self.session.results)} episode(s); still serving {where} (Ctrl-C to stop; "
                     "'Reset with seed' in the viser view runs another episode)")  # fmt: skip
            sys.stdout.flush()

        try:
            self.session.run(should_stop=lambda: self.stopped.is_set() or exit_when_done and self.session.exhausted,
                             on_idle=on_idle)  # fmt: skip
        finally:
            self.close()
        return len(self.session.results)

    def close(self) -> None:
        loop = self.session.loop
        if loop is not None and not loop.done:
            loop.close()
        self.sink.close("interrupted")
        if self.saved is not None:
            self.saved.close()
        self.server.stop()
        if self.rerun is not None:
            self.rerun.stop()


def new_session_dir(record_dir: Path) -> Path:
    """A new folder ``live-<time>`` (``-2``, ``-3``, ... when another session took that name) in ``record_dir``:
    made atomically, so two sessions started in the same second never share one."""
    stem = f"live-{datetime.now():%Y%m%d-%H%M%S}"
    record_dir.mkdir(parents=True, exist_ok=True)
    for n in range(1, 1000):
        run_dir = record_dir / (stem if n == 1 else f"{stem}-{n}")
        try:
            run_dir.mkdir()
            return run_dir
        except FileExistsError:
            continue
    raise FileExistsError(f"{record_dir}: 999 sessions named {stem}; remove some")


def start_live(
    task: str,
    policy: Any,  # TokenPolicy
    config: CapsConfig,
    *,
    method: str = "caps",
    policy_name: str = "",
    episodes: int | None = None,
    first_seed: int = 0,
    connect: str | None = None,
    rerun_viewer: bool = True,
    web_port: int = 9090,
    grpc_port: int = 9876,
    viser_port: int = 8080,
    host: str = "127.0.0.1",
    record_dir: Path | None = Path("recordings"),
    save: Path | None = None,
    fast: bool = False,
    lookahead: bool = True,
    paused: bool = False,
    scene: str | Path | None = None,
    print_fn: Callable[[str], None] = print,
) -> LiveApp:
    """Start the servers (viser; Rerun's gRPC proxy and web viewer unless ``connect`` or not
    ``rerun_viewer``), print their URLs, and build the session; nothing steps until ``LiveApp.run``.

    ``save``: also keep this .rrd file holding the whole session, every episode's recording (the caller has
    checked that it may be written: ``capsviz live --save`` refuses an existing file without ``--overwrite``)."""
    import rerun as rr
    import viser

    from capsviz.apps.evaluated import evaluated_line
    from capsviz.apps.session import LiveSession
    from capsviz.sinks import APPLICATION_ID, DefaultBlueprint, RerunSink, build_blueprint
    from capsviz.viewer import TraceView
    from capsviz.viewer.controls import LiveControls

    blueprint = build_blueprint()
    embedded = DefaultBlueprint(blueprint, APPLICATION_ID)  # one blueprint stream for every episode's recording
    servers = None
    target = connect
    if connect is None and rerun_viewer:
        servers = start_servers(web_port, grpc_port, blueprint, bind_host=host)
        target = servers.grpc_url
    from capsviz.apps.rerun_web import url_host

    server = viser.ViserServer(host=host, port=viser_port, verbose=False)
    loopback = host in ("127.0.0.1", "localhost", "::1")
    viser_url = f"http://{url_host(host)}:{server.get_port()}"
    print_fn(f"viser view:       {viser_url}")
    if not loopback:
        print_fn(f"warning: the viser view listens on {host} and has no authentication: anyone who can reach this "
                 "machine can watch and drive the loop")  # fmt: skip
    if servers is not None:
        print_fn(f"Rerun web viewer: {servers.web_url}")
        print_fn(f"gRPC stream:      {servers.grpc_url}  (native viewer: rerun '{servers.grpc_url}')")
        if not loopback:
            print_fn(f"warning: the Rerun web viewer and gRPC server listen on {host} and have no authentication: "
                     "anyone who can reach this machine can watch")  # fmt: skip
        print_fn("in the Rerun viewer, pick an episode under Sources (the 'capsviz live server' entry holds no data)")
    elif connect is not None:
        print_fn(f"Rerun stream to:  {connect}")
    run_dir = None
    if record_dir is not None:
        run_dir = new_session_dir(record_dir)
        print_fn(f"recording to:     {run_dir}/")
    else:
        print_fn("recording to:     (off)")
    saved = None
    episode_dir = run_dir
    if save is not None:
        from capsviz.apps.save import SessionFile, staging_dir

        episode_dir = run_dir if run_dir is not None else staging_dir(save)
        saved = SessionFile(save, episode_dir, episode_file=live_episode_file, remove_episodes=run_dir is None,
                            warn=lambda line: print(f"capsviz live: warning: {line}", file=sys.stderr))  # fmt: skip
        print_fn(f"saving to:        {save} (every finished episode; the running one when it ends or at Ctrl-C)")
    sys.stdout.flush()

    run_tag = uuid.uuid4().hex[:8]

    def open_recording(e: EpisodeStarted) -> rr.RecordingStream:
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=episode_recording_id(run_tag, e.episode))
        sinks: list[Any] = [rr.GrpcSink(target)] if target is not None else []
        if episode_dir is not None:
            sinks.append(rr.FileSink(str(episode_dir / live_episode_file(e.episode))))
        embedded.set_sinks(rec, *sinks)
        return rec

    # Every send is one chunk per entity, and a web viewer that joins late ingests the server's history a
    # few chunks per frame: sending every 2 s (not 4 times a second) keeps that history short.
    sink = RerunSink(open_recording, flush_steps=100, flush_seconds=2.0, background_flush=True,
                     properties={"mode": "live"})  # fmt: skip
    rerun_sinks: list[Callable[[Event], None]] = [sink] if target is not None or episode_dir is not None else []
    if saved is not None:
        rerun_sinks.append(saved)  # after the sink: an episode's file is final when its EpisodeEnded gets here

    def report(event: Event) -> None:
        if isinstance(event, EpisodeEnded):
            outcome = {True: "success", False: "failure", None: "ended"}[event.success]  # None: no success signal
            print_fn(f"episode {event.episode} seed {event.seed}: {outcome} after "
                     f"{event.steps} steps, {event.gated_chunks}/{event.chunks} chunks gated")  # fmt: skip
            sys.stdout.flush()

    session = LiveSession(task, policy, config, method=method, policy_name=policy_name, sinks=[*rerun_sinks, report],
                          first_seed=first_seed, episodes=episodes, lookahead=lookahead, speed=0.0 if fast else 1.0,
                          interrupt=sink.interrupt, scene=scene, gammas=known_gammas(config))  # fmt: skip
    session.playing = not paused

    def describe_config() -> str:
        return evaluated_line(task, session.method, session.config, shipped_policy=policy_name in ("", task),
                              bundled_scene=scene is None)  # fmt: skip

    controls = LiveControls(server, session, task=task, describe_config=describe_config)
    view = TraceView(server)
    session.on_episode.append(view.set_trace)
    session.on_episode.append(controls.show_episode)
    controls.on_settings.append(view.set_pending_method)

    def on_step(trace: Any) -> None:
        view.show(trace.n_steps - 1)
        controls.refresh()

    session.on_step.append(on_step)
    return LiveApp(session, view, controls, server, sink, servers, viser_url, run_dir, saved)


def live_episode_file(episode: int) -> str:
    """File name of one live episode's recording in the run directory."""
    return f"episode_{episode:04d}.rrd"


def known_gammas(config: CapsConfig) -> dict[str, float]:
    """The gamma a gated ``config`` starts with (calibrated or given on the command line), by gate metric."""
    from capsviz.apps.evaluate import THRESHOLDED_GATES

    return {config.gate: config.gamma} if config.method != "greedy" and config.gate in THRESHOLDED_GATES else {}


def live(task: str, policy: Any, config: CapsConfig, *, exit_when_done: bool = False,
         print_fn: Callable[[str], None] = print, **options: Any) -> int:  # fmt: skip
    """``start_live(...)`` then ``run``: returns the number of finished episodes. Ctrl-C
    (KeyboardInterrupt) finalises the open recording and propagates to the caller."""
    app = start_live(task, policy, config, print_fn=print_fn, **options)
    return app.run(exit_when_done=exit_when_done, print_fn=print_fn)
