"""``ProcessSink``: run a sink in a child process, so that building and writing the recording happens
beside the control loop instead of inside it.

The control loop's process only packs events into columns (``capsviz.sinks.batches``), pickles them and
writes them to a pipe (tens of microseconds per control step); the child turns them into Rerun columns,
sends them and writes the files. The pipe is bounded, so a child that falls behind slows the loop down
instead of growing a backlog.

Crash safety, as ``capsviz record`` promises it:

- ``close(reason)`` (the end of a run, or SIGINT/SIGTERM in the parent) finalises every open recording in
  the child and waits for it.
- If the parent dies without closing (``kill -9``), the child sees the pipe close, finalises the open
  recording as interrupted and exits. If both die at once, the files hold what the child had flushed
  (at least once a second).
- The child ignores SIGINT and SIGTERM: Ctrl-C at a terminal reaches the whole process group, and the
  parent is the one that decides how the run ends.
- An exception in the child (a full disk, say) is sent back and raised in the parent, naming the child's
  error, at the next event or at ``close``.
"""

from __future__ import annotations

import atexit
import multiprocessing
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

from capsviz.runtime.events import EpisodeEnded, Event
from capsviz.sinks.batches import pack_events, unpack_events

SinkFactory = Callable[[], Any]
"""A picklable callable (a module-level class instance) that makes the real sink inside the child."""

_BATCH_SECONDS = 0.1


class SinkProcessError(RuntimeError):
    """The recording process failed, or could not be reached."""


class ProcessSink:
    """A control-loop sink (``sink(event)``) whose real sink, made by ``factory``, runs in a child process.

    Args:
        factory: picklable; called once in the child to make the sink (for example a ``RerunSink``). The
            sink may have ``close(reason)``, as ``RerunSink`` does.
        batch_events: events buffered before they are sent (they are also sent every 0.1 s, and at the end
            of an episode, so that its file is finalised at once). A ``kill -9`` of this process loses at
            most the last 0.1 s of events; the child has flushed the rest, or does on seeing this process gone.
        on_finalised: called in this process with the episode index once the child's sink has handled
            that episode's ``EpisodeEnded`` (for ``RerunSink``: its file is complete). It runs during a
            later event or during ``close``, so it lags the loop a little.
    """

    def __init__(
        self, factory: SinkFactory, *, batch_events: int = 64, on_finalised: Callable[[int], None] | None = None
    ) -> None:
        context = multiprocessing.get_context("spawn")  # the parent holds torch and rerun threads: no fork
        self._conn, child_conn = context.Pipe(duplex=True)
        self._process = context.Process(target=_serve, args=(factory, child_conn), name="capsviz-recording", daemon=True)
        self._process.start()
        child_conn.close()
        self._pending: list[Any] = []
        self._batch_events = batch_events
        self._last_send = time.monotonic()
        self._closed = False
        self._ready = False
        self._on_finalised = on_finalised
        self._finalised: set[int] = set()
        atexit.register(self._abandon)  # before multiprocessing joins its children at exit

    def wait_ready(self, timeout: float = 120.0) -> float:
        """Block until the child has made its sink (it starts in the background; events sent meanwhile
        wait in the pipe). Returns the seconds waited. Raises ``SinkProcessError`` if it failed."""
        start = time.monotonic()
        while not self._ready:
            self._receive(timeout=max(0.0, timeout - (time.monotonic() - start)))
        return time.monotonic() - start

    def wait_finalised(self, episode: int, timeout: float = 600.0) -> float:
        """Block until the child has handled ``episode``'s ``EpisodeEnded`` (for ``RerunSink``: its file is
        complete), which must have been sent. Returns the seconds waited. Raises ``SinkProcessError`` if
        the child failed or did not answer within ``timeout``."""
        start = time.monotonic()
        while episode not in self._finalised:
            self._receive(timeout=max(0.0, timeout - (time.monotonic() - start)))
        return time.monotonic() - start

    def __call__(self, event: Event) -> None:
        self._pending.append(event)
        if (
            isinstance(event, EpisodeEnded)
            or len(self._pending) >= self._batch_events
            or time.monotonic() - self._last_send >= _BATCH_SECONDS
        ):
            self._send_pending()

    def close(self, reason: str = "interrupted") -> None:
        """Send what is buffered, have the child finalise every open recording with ``reason``, and wait
        until it reports them complete. Safe to call more than once. Raises ``SinkProcessError`` if the
        child failed."""
        if self._closed:
            return
        self._closed = True
        closed = False
        try:
            self._send_pending(check=False, then=("close", reason))
            while self._receive(timeout=600) != "closed":
                pass
            closed = True
        finally:
            # After "closed" every file is complete and the child is exiting: no need to wait for the
            # operating system to tear it down (tens of ms); multiprocessing reaps it later.
            self._process.join(timeout=0 if closed else 60)
            self._conn.close()
            atexit.unregister(self._abandon)

    def _abandon(self) -> None:
        """At interpreter exit without ``close``: close the pipe, so that the child finalises and exits."""
        if not self._closed:
            self._closed = True
            self._conn.close()

    def _receive(self, timeout: float | None = None) -> str:
        """Handle one message of the child (waiting at most ``timeout`` seconds for it); returns its kind:
        "ready", "finalised" or "closed". A reported failure is raised as ``SinkProcessError``."""
        if timeout is not None and not self._conn.poll(timeout):
            raise SinkProcessError(f"no answer from the recording process within {timeout:.0f} s")
        try:
            kind, payload = self._conn.recv()
        except (EOFError, OSError) as exc:
            self._closed = True
            raise SinkProcessError(f"the recording process is gone ({type(exc).__name__}); exit code {self._process.exitcode}") from exc
        if kind == "ready":
            self._ready = True
        elif kind == "finalised":
            self._finalised.add(payload)
            if self._on_finalised is not None:
                self._on_finalised(payload)
        elif kind == "error":
            self._closed = True
            raise SinkProcessError(f"recording process failed: {payload}")
        return kind

    def _send_pending(self, check: bool = True, then: tuple[str, str] | None = None) -> None:
        """Send the buffered events as one packed batch (``capsviz.sinks.batches``), then the message
        ``then`` if given."""
        if self._closed and check:
            raise SinkProcessError("the recording process was closed; no more events can be recorded")
        while check and self._conn.poll():  # the child says it is ready, an episode is finalised, or it failed
            self._receive()
        batch, self._pending = self._pending, []
        messages = ([("events", pack_events(batch))] if batch else []) + ([then] if then else [])
        # A signal handler that raises (SIGINT) must not cut a message in half: block them while sending.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        try:
            for message in messages:
                self._conn.send(message)
        except (BrokenPipeError, EOFError, OSError) as exc:
            self._closed = True
            raise SinkProcessError(f"the recording process is gone ({type(exc).__name__}); exit code {self._process.exitcode}") from exc
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        self._last_send = time.monotonic()


_NICENESS = 19
"""The recording process's scheduling priority (``setpriority``; 19 is the lowest: it still runs, and
flushes, on a machine whose every core is busy, only slowly)."""


def _step_aside() -> None:
    """Every thread of this process (rerun's runtime starts some at import) at the lowest priority; threads
    started later inherit it from the thread that starts them.

    No CPU affinity: pinning the recording to the last allowed CPU measured no better on 2 cores (fork,
    300 s of interleaved blocks: +4.3% against +3.1% unpinned, each +-3.5%), and several runs sharing a
    node (an eval sweep) would all have pinned their recording processes to that one CPU."""
    for tid in (int(t) for t in os.listdir("/proc/self/task")) if os.path.isdir("/proc/self/task") else (0,):
        try:
            os.setpriority(os.PRIO_PROCESS, tid, _NICENESS)
        except (ProcessLookupError, PermissionError):  # a thread that just ended; or a locked-down system
            pass


def _serve(factory: SinkFactory, conn: Any) -> None:
    """The child: make the sink, feed it every batch, finalise on close or when the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # Below the loop's priority: on a busy machine the recording (and rerun's threads) waits for the
    # loop rather than taking its core; the pipe holds the events meanwhile, and close() waits for them.
    _step_aside()
    sink = None
    try:
        sink = factory()
        _step_aside()  # and the threads the sink started
        conn.send(("ready", None))
        while True:
            try:
                kind, payload = conn.recv()
            except (EOFError, OSError):  # the parent died without closing
                _close(sink, "interrupted: the control loop's process ended without closing the recording")
                return
            if kind == "close":
                _close(sink, payload)
                conn.send(("closed", None))
                # Every recording is finalised: skip the interpreter's shutdown (rerun's exit hooks take
                # about a second), which the parent would otherwise wait for.
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(0)
            for event in unpack_events(payload):
                sink(event)
                if isinstance(event, EpisodeEnded):
                    conn.send(("finalised", event.episode))
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        text = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=8)}"
        try:
            if sink is not None:
                _close(sink, f"recording failed: {type(exc).__name__}: {exc}")
        except BaseException:  # noqa: BLE001 - the first error is the one to report
            pass
        try:
            conn.send(("error", text))
        except (BrokenPipeError, OSError):
            pass


def _close(sink: Any, reason: str) -> None:
    if hasattr(sink, "close"):
        sink.close(reason)
