"""``ProcessSink``: run a sink in a child process, so that building and writing the recording happens
beside the control loop instead of inside it.

The hand-over is durable. The control loop's process packs each batch of events into columns
(``capsviz.trace.batches``), appends it to the episode's journal file (``episode_NNNN.journal`` in the
journal directory, one length-prefixed pickle per batch: ``capsviz.trace.journal``) and only then tells the child, over a pipe, how
many bytes to read. Once a ``write`` returned, a ``kill -9`` of either process, or of both, cannot lose
the batch: the child, or whoever reads the journal later (``capsviz.trace.journal``), has it. The child
deletes an episode's journal once the episode's file is complete (its sink handled ``EpisodeEnded``).

Crash safety, as ``capsviz record`` promises it:

- ``close(reason)`` (the end of a run, or SIGINT/SIGTERM in the parent) finalises every open recording in
  the child and waits for it.
- If the parent dies without closing (``kill -9``), the child goes on reading: every batch announced
  on the pipe, then whatever else the journals hold, then finalises the open recording as interrupted.
  A report it cannot deliver (the parent is gone: ``EPIPE``) never stops it.
- If both die at once, the journals hold every batch that was handed over; the loop buffers at most
  0.1 s (or ``batch_events`` events) before handing them over.
- If the child dies, or stops answering for ``stall_seconds`` (it sends a heartbeat every second, so a
  merely slow child is not taken for a stopped one), the parent kills it, replays the journals of the
  episodes it had not finished into the sink made in this process, finalises the open one as
  interrupted, and raises ``SinkProcessError`` saying so in one line.
- Back-pressure: the loop waits while the child is more than ``max_behind`` batches behind, and hands over
  an episode's end only once fewer than ``max_episodes_behind`` ended episodes wait to be finalised (one
  by default: a kill of both processes leaves at most one ended episode, and the running one, as journals),
  so that the journals, and the time ``close`` waits for the child to catch up, stay bounded. The child
  runs at the loop's priority: the loop waits for it at each episode's end, so a lower one would only
  starve it, and the run, beside busy neighbours.
- The child ignores SIGINT and SIGTERM: Ctrl-C at a terminal reaches the whole process group, and the
  parent is the one that decides how the run ends.
- An exception in the child (a full disk, say) is sent back and raised in the parent, naming the child's
  error, at the next event or at ``close``; its journals stay on disk.
"""

from __future__ import annotations

import atexit
import errno
import itertools
import multiprocessing
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NoReturn

from capsviz.runtime.events import EpisodeEnded, Event
from capsviz.trace.journal import journal_frame, read_journal
from capsviz.trace.schema import JOURNAL_GLOB, JOURNAL_SUFFIX

SinkFactory = Callable[[], Any]
"""A picklable callable (a module-level class instance) that makes the real sink inside the child."""

_BATCH_SECONDS = 0.1
_HEARTBEAT_SECONDS = 1.0
_ACK_EVERY = 32
"""The child says how many batches it read at least this often (and whenever it has read every one)."""
STALL_SECONDS = 60.0
"""Default ``stall_seconds``. Generous: on a busy machine even the heartbeat can
wait seconds for the CPU (and for the interpreter lock, held by the starved main thread)."""
_STARTUP_FACTOR = 5
"""Before it says it is ready the child is still importing (no heartbeat yet): it gets this many times
``stall_seconds``."""
MAX_EPISODES_BEHIND = 1
"""Default ``max_episodes_behind``: ended episodes the child may have left to finalise (the loop waits for
them before it hands over the end of another)."""
MAX_BEHIND = 200
"""Default ``max_behind``: batches the child may have unread (one batch per ``_BATCH_SECONDS`` at most). The
journal keeps them safe whatever the backlog; the bound keeps ``close``'s wait for it, and the pipe, small."""


def journal_file(directory: Path, episode: int) -> Path:
    """The journal of episode ``episode`` in ``directory``."""
    return directory / f"episode_{episode:04d}{JOURNAL_SUFFIX}"


def journal_episode(path: Path) -> int:
    """The episode index of a journal file."""
    return int(path.name.removeprefix("episode_").removesuffix(JOURNAL_SUFFIX))


def journals(directory: Path) -> list[Path]:
    """The journal files in ``directory``, in episode order."""
    return sorted(directory.glob(JOURNAL_GLOB), key=journal_episode)


class SinkProcessError(RuntimeError):
    """The recording process failed, died or stopped answering; the message is one line."""

    def __init__(self, message: str, *, storage: bool = False) -> None:
        super().__init__(message)
        self.storage = storage
        """The cause is the file system (a full disk, a read-only or unwritable directory)."""


class ProcessSink:
    """A control-loop sink (``sink(event)``) whose real sink, made by ``factory``, runs in a child process.

    Args:
        factory: picklable; called once in the child to make the sink (for example a ``RerunSink``). The
            sink may have ``close(reason)``, as ``RerunSink`` does. Called again in this process if the
            child dies, to finish what it was handed.
        journal: directory of the hand-over journals (``capsviz record``: the run directory); None: a
            temporary one, removed at ``close``.
        batch_events: events buffered before they are handed over (they are also handed over every 0.1 s,
            and at the end of an episode).
        on_finalised: called in this process with (episode, success) once the sink has handled that
            episode's ``EpisodeEnded`` (for ``RerunSink``: its file is complete). It runs during a later
            event or during ``close``, so it lags the loop a little.
        max_behind: the loop waits while the child has more than this many batches unread.
        max_episodes_behind: the loop hands over an episode's end only while fewer than this many ended
            episodes wait to be finalised by the child (it waits for them otherwise).
        stall_seconds: a child that sends nothing (not even its heartbeat) for this long is taken for
            stopped or hung.
    """

    def __init__(
        self,
        factory: SinkFactory,
        *,
        journal: Path | None = None,
        batch_events: int = 64,
        on_finalised: Callable[[int, bool], None] | None = None,
        max_behind: int = MAX_BEHIND,
        max_episodes_behind: int = MAX_EPISODES_BEHIND,
        stall_seconds: float = STALL_SECONDS,
    ) -> None:
        if max_episodes_behind < 1 or max_behind < 1:
            raise ValueError(f"max_behind and max_episodes_behind must be >= 1 (got {max_behind}, {max_episodes_behind})")
        self._own_journal = journal is None
        self.journal = Path(tempfile.mkdtemp(prefix="capsviz-journal-")) if journal is None else Path(journal)
        self._factory = factory
        context = multiprocessing.get_context("spawn")  # the parent holds torch and rerun threads: no fork
        self._conn, child_conn = context.Pipe(duplex=True)
        self._process = context.Process(target=_serve, args=(factory, child_conn, self.journal), name="capsviz-recording",
                                        daemon=True)  # fmt: skip
        # Rerun logs a failed write on stderr, several lines per file; the child reports it as one error.
        rust_log = os.environ.get("RUST_LOG")
        os.environ["RUST_LOG"] = rust_log if rust_log is not None else "off"
        try:
            self._process.start()
        finally:
            if rust_log is None:
                del os.environ["RUST_LOG"]
        child_conn.close()
        self._pending: list[Any] = []
        self._batch_events = batch_events
        self._max_behind = max_behind
        self._max_episodes_behind = max_episodes_behind
        self._ended: set[int] = set()  # episodes whose end was handed over and that the child has not finalised
        self._stall_seconds = stall_seconds
        self._last_send = time.monotonic()
        self._last_heard = time.monotonic()
        self._closed = False
        self._unraised: SinkProcessError | None = None
        self._child_closed = False  # the child answered "close": every recording is complete, it is exiting
        self._ready = False
        self._on_finalised = on_finalised
        self._finalised: set[int] = set()
        self._open: dict[int, int] = {}  # episode -> fd of its journal, while the loop runs it
        self._journaled: set[int] = set()
        self._sent = 0  # batches announced to the child
        self._read = 0  # ... and read by it
        atexit.register(self._abandon)  # before multiprocessing joins its children at exit

    @property
    def pid(self) -> int | None:
        """The recording process's id."""
        return self._process.pid

    def wait_ready(self, timeout: float = 120.0) -> float:
        """Block until the child has made its sink (it starts in the background; events handed over
        meanwhile wait in the journal). Returns the seconds waited. Raises ``SinkProcessError`` if it failed."""
        start = time.monotonic()
        while not self._ready:
            self._receive(timeout=max(0.0, timeout - (time.monotonic() - start)))
        return time.monotonic() - start

    def wait_finalised(self, episode: int, timeout: float = 600.0) -> float:
        """Block until the child has handled ``episode``'s ``EpisodeEnded`` (for ``RerunSink``: its file is
        complete), which must have been handed over. Returns the seconds waited. Raises ``SinkProcessError``
        if the child failed or did not answer within ``timeout``."""
        start = time.monotonic()
        while episode not in self._finalised:
            self._receive(timeout=max(0.0, timeout - (time.monotonic() - start)))
        return time.monotonic() - start

    def __call__(self, event: Event) -> None:
        self._pending.append(event)
        if isinstance(event, EpisodeEnded) or len(self._pending) >= self._batch_events or time.monotonic() - self._last_send >= _BATCH_SECONDS:
            self._send_pending()

    def close(self, reason: str = "interrupted") -> None:
        """Hand over what is buffered, have the child finalise every open recording with ``reason``, and
        wait until it reports them complete. Safe to call more than once. Raises ``SinkProcessError`` if
        the child failed, died or stopped answering (then what it was handed is finished here)."""
        if self._closed:
            if self._unraised is not None:  # the take-over's error, which a signal overtook
                error, self._unraised = self._unraised, None
                raise error
            return
        closed = False
        try:
            self._send_pending(then=("close", reason))
            self._closed = True
            while not self._child_closed:  # its "closed" may already have been read while handing over
                self._await(reason)
            closed = True
        finally:
            self._closed = True
            # After "closed" every file is complete and the child is exiting: no need to wait for the
            # operating system to tear it down (tens of ms); multiprocessing reaps it later.
            if self._process.is_alive() and not closed:
                self._process.join(timeout=5)
            self._conn.close()
            for fd in self._open.values():
                os.close(fd)
            self._open.clear()
            if self._own_journal:
                shutil.rmtree(self.journal, ignore_errors=True)
            atexit.unregister(self._abandon)

    # -- the child's answers ------------------------------------------------------------------------------

    def _await(self, reason: str) -> str:
        """Handle the child's next message; if it dies or stalls, take over (which raises)."""
        try:
            return self._receive(timeout=self._silence_limit())
        except _ChildGone as gone:
            self._take_over(str(gone), reason)

    def _receive(self, timeout: float | None = None) -> str:
        """Handle one message of the child (waiting at most ``timeout`` seconds for it); returns its kind:
        "ready", "alive", "read", "finalised" or "closed". A reported failure is raised as
        ``SinkProcessError``; a dead or silent child as ``_ChildGone``."""
        if timeout is not None and not self._conn.poll(timeout):
            if not self._process.is_alive():
                raise _ChildGone(self._gone_text())
            raise _ChildGone(f"the recording process (pid {self.pid}) sent nothing for {timeout:.0f} s (stopped or hung)")
        try:
            kind, payload = self._conn.recv()
        except (EOFError, OSError):
            raise _ChildGone(self._gone_text()) from None
        self._last_heard = time.monotonic()
        if kind == "ready":
            self._ready = True
        elif kind == "read":
            self._read += payload
        elif kind == "finalised":
            episode, success = payload
            self._finalised.add(episode)
            self._ended.discard(episode)
            if self._on_finalised is not None:
                self._on_finalised(episode, success)
        elif kind == "closed":
            self._child_closed = True
        elif kind == "error":
            text, storage = payload
            self._closed = True
            raise SinkProcessError(f"the recording process failed: {text}", storage=storage)
        return kind

    def _silence_limit(self) -> float:
        return self._stall_seconds * (1 if self._ready else _STARTUP_FACTOR)

    def _gone_text(self) -> str:
        self._process.join(timeout=2)
        code = self._process.exitcode
        how = f"killed by {signal.Signals(-code).name}" if code is not None and code < 0 else f"exit code {code}"
        return f"the recording process (pid {self.pid}) died ({how})"

    # -- handing over -------------------------------------------------------------------------------------

    def _send_pending(self, then: tuple[str, str] | None = None) -> None:
        """Journal the buffered events (one frame per episode) and announce them to the child, then the
        message ``then`` if given; wait while the child is more than ``max_behind`` batches behind."""
        if self._closed:
            raise SinkProcessError("the recording process was closed; no more events can be recorded")
        if any(isinstance(event, EpisodeEnded) for event in self._pending):  # back-pressure, in episodes
            try:
                while not self._child_closed and len(self._ended) >= self._max_episodes_behind:
                    self._receive(timeout=self._silence_limit())
            except _ChildGone as exc:
                self._take_over(str(exc), then[1] if then else None)
        # A signal handler that raises (SIGINT) must not drop the batch, or cut a frame or a message in half.
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        gone: _ChildGone | None = None
        try:
            batch, self._pending = self._pending, []
            for episode, events in _by_episode(batch):
                size = self._journal(episode, events)
                try:
                    self._conn.send(("events", (episode, size)))
                    self._sent += 1
                    if isinstance(events[-1], EpisodeEnded):
                        self._ended.add(episode)
                except OSError:  # BrokenPipeError, ConnectionResetError: the child is gone; the journal has it
                    gone = _ChildGone(self._gone_text())
            if then is not None and gone is None:
                try:
                    self._conn.send(then)
                except OSError:
                    gone = _ChildGone(self._gone_text())
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        self._last_send = time.monotonic()
        if gone is not None:
            self._take_over(str(gone), then[1] if then else None)
        try:
            while not self._child_closed and self._conn.poll():  # the child is ready, has read, finalised an episode, failed, or closed
                self._receive()
            while not self._child_closed and self._sent - self._read > self._max_behind:  # back-pressure
                self._receive(timeout=self._silence_limit())
        except _ChildGone as exc:
            self._take_over(str(exc), then[1] if then else None)

    def _journal(self, episode: int, events: list[Event]) -> int:
        """Append one frame of ``events`` to the episode's journal; returns its size in bytes."""
        frame = journal_frame(events)
        path = journal_file(self.journal, episode)
        try:
            fd = self._open.get(episode)
            if fd is None:
                if episode in self._journaled:  # its journal may still be being removed by the child
                    raise ValueError(f"episode index {episode} was handed over before: each episode needs its own index")
                self._journaled.add(episode)
                fd = self._open[episode] = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            view = memoryview(frame)
            while view:
                view = view[os.write(fd, view) :]
        except OSError as exc:
            self._closed = True
            raise SinkProcessError(f"cannot write {path}: {exc.strerror or exc}", storage=True) from None
        if isinstance(events[-1], EpisodeEnded):
            os.close(self._open.pop(episode))
        return len(frame)

    # -- when the child is gone ---------------------------------------------------------------------------

    def _take_over(self, why: str, reason: str | None) -> NoReturn:
        """The child died or stalled: kill it, finish the journaled episodes in this process, raise."""
        blocked = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})  # all of it, or a signal leaves it half done
        self._closed = True
        pending, self._pending = self._pending, []
        finished: list[int] = []
        interrupted: list[int] = []
        try:
            if self._process.is_alive():
                self._process.kill()  # SIGKILL: a stopped process dies of it too
                self._process.join(timeout=10)
                why += "; killed it"
            for fd in self._open.values():
                os.close(fd)
            self._open.clear()
            sink = self._factory()
            open_episodes: set[int] = set()
            journaled = (event for path in journals(self.journal) for event in read_journal(path)[0])  # one journal at a time
            for event in itertools.chain(journaled, pending):
                sink(event)
                open_episodes.add(event.episode)
                if isinstance(event, EpisodeEnded):
                    open_episodes.discard(event.episode)
                    finished.append(event.episode)
                    self._report_finalised(event)
            interrupted = sorted(open_episodes)
            if hasattr(sink, "close"):
                sink.close(f"{reason or 'interrupted'}; {why}")
            for path in journals(self.journal):
                path.unlink()
            done = ", ".join([*(f"episode {e} finished" for e in finished), *(f"episode {e} interrupted" for e in interrupted)])
            error = SinkProcessError(f"{why}; the loop's process wrote what it had handed over ({done or 'nothing was left'})")
        except Exception as exc:  # noqa: BLE001 - the journals stay for `capsviz inspect`
            error = SinkProcessError(f"{why}; finishing its recordings in the loop's process failed too "
                                     f"({type(exc).__name__}: {exc}); the journals in {self.journal} keep the events",
                                     storage=isinstance(exc, OSError))  # fmt: skip
        except BaseException:
            signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
            raise
        # A signal that came meanwhile raises as the mask is restored, before this error could: close() raises it then.
        self._unraised = error
        signal.pthread_sigmask(signal.SIG_SETMASK, blocked)
        self._unraised = None
        raise error

    def _report_finalised(self, event: EpisodeEnded) -> None:
        if event.episode not in self._finalised:
            self._finalised.add(event.episode)
            if self._on_finalised is not None:
                self._on_finalised(event.episode, bool(event.success))

    def _abandon(self) -> None:
        """At interpreter exit without ``close``: close the pipe, so that the child finalises and exits."""
        if not self._closed:
            self._closed = True
            self._conn.close()


class _ChildGone(SinkProcessError):
    """The child died or stopped answering (``ProcessSink`` takes over from it)."""


def _by_episode(events: list[Event]) -> Iterator[tuple[int, list[Event]]]:
    """Consecutive runs of events of one episode."""
    run: list[Event] = []
    for event in events:
        if run and event.episode != run[0].episode:
            yield run[0].episode, run
            run = []
        run.append(event)
    if run:
        yield run[0].episode, run


class _Reports:
    """The child's side of the pipe's replies: thread-safe, and silent once the parent is gone (a reply
    that cannot be delivered must never stop the child from finishing what it was handed)."""

    def __init__(self, conn: Any) -> None:
        self.conn, self.lock, self.parent_alive = conn, threading.Lock(), True

    def say(self, message: tuple[str, Any]) -> None:
        with self.lock:
            if not self.parent_alive:
                return
            try:
                self.conn.send(message)
            except OSError:  # EPIPE, ECONNRESET: the parent died
                self.parent_alive = False

    def heartbeat(self) -> None:
        while self.parent_alive:
            time.sleep(_HEARTBEAT_SECONDS)
            self.say(("alive", None))


class _Journals:
    """The child's reading position in every episode's journal."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.offsets: dict[int, int] = {}

    def read(self, episode: int, size: int) -> list[Event]:
        events, self.offsets[episode] = read_journal(journal_file(self.directory, episode), self.offsets.get(episode, 0), size)
        return events

    def rest(self) -> list[Event]:
        """Everything journaled but never announced (the parent died between the two)."""
        events: list[Event] = []
        for path in journals(self.directory):
            episode = journal_episode(path)
            more, self.offsets[episode] = read_journal(path, self.offsets.get(episode, 0))
            events += more
        return events

    def remove(self, episode: int) -> None:
        """The episode's file is complete: its journal has done its job (an index used again starts afresh)."""
        self.offsets.pop(episode, None)
        journal_file(self.directory, episode).unlink(missing_ok=True)

    def remove_all(self) -> None:
        for path in journals(self.directory):
            self.remove(journal_episode(path))


def _hold(directory: Path) -> bool:
    """Take the run directory's lock, which went with the parent: no other run may start in it while this
    process finishes the parent's recordings. False when another run holds it already."""
    from capsviz.sinks.run_dir import RunBusyError, RunDirError, RunLock

    try:
        _HELD_BY_ORPHAN.append(RunLock(directory))
        _HELD_BY_ORPHAN[-1].acquire()
    except RunBusyError:
        return False
    except (RunDirError, OSError):  # no lock to take (the directory is gone or cannot be written): write what can be
        pass
    return True


_HELD_BY_ORPHAN: list[Any] = []
"""The lock an orphaned child holds until it exits."""


def _serve(factory: SinkFactory, conn: Any, directory: Path) -> None:
    """The child: make the sink, feed it every batch, finalise on close or when the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    reports = _Reports(conn)
    threading.Thread(target=reports.heartbeat, name="capsviz-heartbeat", daemon=True).start()
    journal = _Journals(directory)
    sink: Any = None
    unread = 0  # batches read since the last "read" reply

    def handle(events: list[Event]) -> None:
        for event in events:
            sink(event)
            if isinstance(event, EpisodeEnded):  # its file is complete and listed: the journal has done its job
                journal.remove(event.episode)
                reports.say(("finalised", (event.episode, bool(event.success))))

    try:
        sink = factory()
        reports.say(("ready", None))
        while True:
            try:
                kind, payload = conn.recv()
            except (EOFError, OSError):  # the parent died without closing
                reports.parent_alive = False
                if not _hold(directory):  # a new run took the directory since: its files are not this run's to write
                    return
                handle(journal.rest())
                _close(sink, "interrupted: the control loop's process ended without closing the recording")
                journal.remove_all()
                return
            if kind == "close":
                _close(sink, payload)
                journal.remove_all()
                reports.say(("closed", None))
                # Every recording is finalised: skip the interpreter's shutdown (rerun's exit hooks take
                # about a second), which the parent would otherwise wait for.
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(0)
            episode, size = payload
            handle(journal.read(episode, size))
            unread += 1
            if unread >= _ACK_EVERY or not conn.poll():  # one reply per burst, not per batch: the loop reads them all
                reports.say(("read", unread))
                unread = 0
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        text = f"{type(exc).__name__}: {exc}"
        storage = isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EROFS, errno.EACCES, errno.EDQUOT, errno.EPERM)
        try:
            if sink is not None:
                _close(sink, f"recording failed: {text}")
        except BaseException:  # noqa: BLE001 - the first error is the one to report
            pass
        if not storage:
            text += " | " + traceback.format_exc(limit=4).replace("\n", " | ")
        reports.say(("error", (text.strip(" |"), storage)))
        # A file writer that failed (a full disk) would hang rerun's exit hook: the parent has the error.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(1)


def _close(sink: Any, reason: str) -> None:
    if hasattr(sink, "close"):
        sink.close(reason)
