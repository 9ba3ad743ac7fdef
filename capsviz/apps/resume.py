"""Going on with a local run directory that a crash or a signal stopped (``capsviz record --resume``).

What a stopped run leaves, and what becomes of it:

- an episode listed in ``results.json`` whose ``.rrd`` is complete (Rerun's footer): kept as it is;
- a hand-over journal holding a whole episode (its end was handed over; the recording process had not
  finished its file): made into the episode's ``.rrd`` (with its ghost paths, rolled out from the MuJoCo
  states the journal holds) and listed, exactly as the recording process would have;
- a journal of an episode the loop had not ended, and an ``.rrd`` that is not listed (the episode a
  signal interrupted, or a file cut by a kill): removed, and the episode runs again from its seed (each
  chunk's seed is a function of the episode's seed, so it runs as it would have).

The run's identity is its ``results.json`` ``info``: a resume must be the same command (``KEY_FIELDS``
and the decoding config), and keeps the run id, so every recording of the run names one run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from capsviz.apps.episode_store import MANIFEST
from capsviz.runtime.events import EpisodeEnded, EpisodeStarted
from capsviz.sinks.process import journal_episode, journals
from capsviz.sinks.run_dir import RESULTS_JSON, ResultsFile, RunDirError, RunRecorder
from capsviz.trace.journal import read_journal
from capsviz.trace.rrd import has_footer
from capsviz.trace.schema import EPISODE_GLOB, episode_file

KEY_FIELDS = ("task", "scene", "method", "policy", "seeds", "cameras", "lookahead", "ghost_horizon")
"""The ``info`` entries a resumed run must share with the run in the directory (and ``config``)."""


class NothingToResumeError(RunDirError):
    """``--resume`` where the directory holds no local run."""


def read_run_info(out: Path) -> dict[str, Any]:
    """The ``info`` of the local run in ``out`` (its ``results.json``).

    Raises:
        NothingToResumeError: no readable ``results.json`` of a run there.
    """
    if (out / MANIFEST).is_file():
        raise NothingToResumeError(f"--resume: {out} holds a run of the Ray backend; resume it with --backend ray")
    try:
        info = json.loads((out / RESULTS_JSON).read_text())["info"]
        info["run_id"]  # noqa: B018 - a table of a run names its run
    except FileNotFoundError:
        raise NothingToResumeError(f"--resume: {out} holds no run to resume ({RESULTS_JSON} is missing); drop --resume to start one") from None
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise NothingToResumeError(f"--resume: {out / RESULTS_JSON} is not a run's results table ({type(exc).__name__}: {exc})") from None
    return info


def different(existing: dict[str, Any], info: dict[str, Any]) -> list[str]:
    """The ``KEY_FIELDS`` (and ``config.<field>`` entries) where ``info`` is not the run ``existing``."""

    def plain(value: Any) -> Any:
        return json.loads(json.dumps(value, default=str))

    names = [k for k in KEY_FIELDS if plain(existing.get(k)) != plain(info.get(k))]
    old, new = plain(existing.get("config") or {}), plain(info.get("config") or {})
    return names + [f"config.{k}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


@dataclass(frozen=True)
class Recovered:
    """What ``recover`` found in a stopped run directory."""

    kept: tuple[int, ...]
    """Episodes listed, with complete files: not run again."""
    rebuilt: tuple[int, ...]
    """Episodes whose files were made from their hand-over journals (and are now listed)."""

    @property
    def complete(self) -> set[int]:
        return {*self.kept, *self.rebuilt}


def recover(make_sink: RunRecorder) -> Recovered:
    """Bring the stopped run in ``make_sink.out`` (locked by this process) to its complete episodes: keep
    the listed ones, make the whole journaled ones into files (with ``make_sink``, in this process), remove
    the rest. ``make_sink.results`` is the resumed run's ``info``; the table is rewritten with it."""
    out = make_sink.out
    table = ResultsFile.read(out)
    rows = [r for r in table.rows if (out / str(r.get("file", ""))).is_file() and has_footer(out / str(r["file"]))]
    ResultsFile.from_rows(out, dict(make_sink.results or table.info), rows).write()
    kept = {int(r["episode_ix"]) for r in rows}
    rebuilt: list[int] = []
    whole: list[list[Any]] = []
    for path in journals(out):
        if journal_episode(path) in kept:
            continue
        try:
            events, _ = read_journal(path)
        except Exception:  # noqa: BLE001 - a damaged journal (unpickling fails in many ways): its episode runs again
            events = []
        if events and isinstance(events[0], EpisodeStarted) and isinstance(events[-1], EpisodeEnded):
            whole.append(events)
    if whole:
        sink = make_sink()
        for events in whole:
            for event in events:
                sink(event)
            rebuilt.append(events[0].episode)
        if hasattr(sink, "close"):
            sink.close("run ended")
    for path in journals(out):
        path.unlink()
    listed = {episode_file(e) for e in kept | set(rebuilt)}
    for path in out.glob(EPISODE_GLOB):  # the episode a signal or a kill cut: it runs again
        if path.name not in listed:
            path.unlink()
    return Recovered(tuple(sorted(kept)), tuple(sorted(rebuilt)))
