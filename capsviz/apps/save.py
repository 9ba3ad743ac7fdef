"""``capsviz live --save FILE``: the whole live session in one .rrd file, as Rerun's own ``--save`` does.

A live session is one recording per episode. Rerun cannot append a second recording to an .rrd file (a
file is one stream with one footer; two files concatenated fail ``rerun rrd verify``), so ``SessionFile``
keeps each episode in its own file and, whenever one ends, merges every finished episode into ``FILE``
with ``rerun rrd merge`` (a background thread; written beside ``FILE`` and renamed over it, so ``FILE``
is always a whole file, never a half-written one). At the end the interrupted episode joins them. The
episode files are the run directory's when the session records one, else a hidden directory beside
``FILE``, removed once ``FILE`` holds them.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path

from capsviz.runtime.events import EpisodeEnded, Event

MERGE_TIMEOUT = 600.0
"""Seconds one ``rerun rrd merge`` may take before it counts as failed."""


def staging_dir(path: Path) -> Path:
    """A new hidden directory beside ``path`` for the episode files of a session that keeps no run directory."""
    return Path(tempfile.mkdtemp(prefix=f".{path.name}.episodes-", dir=path.parent))


class SessionFile:
    """A sink that keeps ``path`` holding every finished episode of the session (episode files in
    ``episode_dir``, named by ``episode_file``). Place it after the ``RerunSink`` that writes those files, so
    an episode's file is finalised before its ``EpisodeEnded`` arrives here; call ``close`` after the sink's.

    Args:
        path: the .rrd file to write (checked by the command: new, or replaced with ``--overwrite``).
        episode_dir: where the session's ``RerunSink`` writes one file per episode.
        episode_file: episode index -> its file name in ``episode_dir``.
        remove_episodes: delete ``episode_dir`` once ``path`` holds all of it (a staging directory).
        warn: gets one line when a merge fails (``path`` then keeps what it held).
    """

    def __init__(self, path: Path, episode_dir: Path, *, episode_file: Callable[[int], str], remove_episodes: bool = False,
                 warn: Callable[[str], None] = print) -> None:  # fmt: skip
        from capsviz.apps.rerun_web import rerun_executable

        self.path, self.episode_dir = Path(path), Path(episode_dir)
        self.episode_file, self.remove_episodes, self.warn = episode_file, remove_episodes, warn
        self.executable = rerun_executable()
        self.saved = 0
        """Episodes ``path`` holds now."""
        self._finished: list[Path] = []
        self._lock = threading.Lock()  # one merge at a time; guards _finished
        self._wake = threading.Event()
        self._closing = False
        self._worker = threading.Thread(target=self._merge_when_woken, name="capsviz-save", daemon=True)
        self._worker.start()

    def __call__(self, event: Event) -> None:
        if isinstance(event, EpisodeEnded):
            with self._lock:
                self._finished.append(self.episode_dir / self.episode_file(event.episode))
            self._wake.set()

    def close(self) -> None:
        """Merge every episode file there is (the interrupted one included) into ``path``, once, and stop.
        Call after the ``RerunSink`` has finalised its files. Safe to call more than once."""
        if self._closing:
            return
        self._closing = True
        self._wake.set()
        self._worker.join()
        with self._lock:
            files = sorted(self.episode_dir.glob("*.rrd")) if self.episode_dir.is_dir() else []
            done = self._merge(files)
        if done and self.remove_episodes:
            shutil.rmtree(self.episode_dir, ignore_errors=True)

    def _merge_when_woken(self) -> None:
        while True:
            self._wake.wait()
            self._wake.clear()
            if self._closing:
                return
            with self._lock:
                self._merge(list(self._finished))

    def _merge(self, files: list[Path]) -> bool:
        """Write ``files`` merged into ``path`` (through a temporary file renamed over it); True when ``path``
        now holds them all. No files: ``path`` is left as it is (an existing file is never replaced by nothing)."""
        files = [f for f in files if f.is_file()]
        if not files:
            return True
        if len(files) == self.saved:
            return True
        if self.executable is None:
            self.warn(f"--save {self.path}: the rerun executable was not found; the episodes stay in {self.episode_dir}")
            return False
        tmp = ""
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)  # checked creatable at start (check_save_file)
            fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".tmp", dir=self.path.parent)
            os.fchmod(fd, 0o644)  # a user's file, not mkstemp's private 0600
            os.close(fd)
            done = subprocess.run([self.executable, "rrd", "merge", *map(str, files), "-o", tmp], stdin=subprocess.DEVNULL,
                                  capture_output=True, text=True, timeout=MERGE_TIMEOUT,
                                  env=os.environ | {"RUST_LOG": "warn"})  # fmt: skip
            if done.returncode != 0:
                lines = (done.stderr or "").strip().splitlines()
                raise OSError(lines[-1] if lines else f"rerun rrd merge exit code {done.returncode}")
            os.replace(tmp, self.path)
        except (OSError, subprocess.TimeoutExpired) as exc:
            self.warn(f"--save {self.path}: could not write it ({' '.join(str(exc).split())}); it keeps its "
                      f"{self.saved} episode(s), every episode is in {self.episode_dir}")  # fmt: skip
            return False
        finally:
            if tmp and os.path.exists(tmp):
                os.unlink(tmp)
        self.saved = len(files)
        return True
