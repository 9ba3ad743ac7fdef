"""``capsviz.trace.batches``: a batch of trace events crosses ``ProcessSink``'s pipe as columns and comes
back as the same events, in the same order, with the same types, shapes and dtypes; ``capsviz.trace.journal``
gives back the complete frames of a journal."""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from capsviz.caps import preset
from capsviz.runtime.events import ChunkDecided, ConfigChanged, Event, StepTaken
from capsviz.trace.batches import pack_events, unpack_events
from capsviz.trace.journal import journal_frame, read_journal


@pytest.fixture(scope="module")
def events() -> list[Event]:
    """Two gated CAPS episodes on fork with ghost paths: chunks with and without proposals (gamma about the
    calibrated one, which gates about a quarter of the chunks)."""
    from capsviz.policy.checkpoints import load_policy
    from capsviz.runtime import run_episodes

    captured: list[Event] = []
    run_episodes("fork", load_policy("fork"), preset("caps", gamma=1.6), [0, 5], sinks=[captured.append], method="caps",
                 batch_size=2, lookahead=True)  # fmt: skip
    gated = {len(e.cut) for e in captured if isinstance(e, ChunkDecided)}
    assert 0 in gated and len(gated) > 1, "the fixture must mix chunks with and without proposals"
    return captured


def assert_same(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and x.dtype == y.dtype and x.shape == y.shape, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert type(x) is type(y) and x == y, f.name


def round_trip(batch: list[Any]) -> list[Any]:
    return unpack_events(pickle.loads(pickle.dumps(pack_events(batch))))


def test_a_batch_comes_back_as_the_same_events_in_order(events: list[Event]) -> None:
    for start in range(0, len(events), 64):
        batch = events[start : start + 64]
        back = round_trip(batch)
        assert len(back) == len(batch)
        for a, b in zip(batch, back, strict=True):
            assert_same(a, b)


def test_fields_that_cannot_be_stacked_keep_their_values() -> None:
    step = StepTaken(episode=0, step=0, sim_time=0.1, action=np.zeros(2, np.float32), state=np.zeros(5, np.float32), ee_pos=np.zeros(3), body_pos=np.zeros((3, 3)),
                     body_quat=np.zeros((3, 4)), subgoal="reach", subgoal_index=0, subgoal_distance=0.3, progress=0.1)  # fmt: skip
    with_image = dataclasses.replace(step, image=np.zeros((4, 6, 3), np.uint8))
    other_dtype = dataclasses.replace(step, state=step.state.astype(np.float64))
    scalar_array = dataclasses.replace(step, action=np.float32(0.5) * np.ones((), np.float32))
    change = ConfigChanged(episode=0, step=3, chunk=1, method="caps", config={"gamma": 1.0, "n_mcmc": 5}, previous={"gamma": 2.0, "n_mcmc": 5})
    batch = [step, with_image, change, other_dtype, scalar_array, step]
    for a, b in zip(batch, round_trip(batch), strict=True):
        assert_same(a, b)


@dataclasses.dataclass(frozen=True)
class _OneField:
    values: np.ndarray


def test_a_class_of_one_field_comes_back_too() -> None:
    batch = [_OneField(np.full(3, k, np.float32)) for k in range(6)]
    back = round_trip(batch)
    assert len(back) == 6
    for a, b in zip(batch, back, strict=True):
        assert_same(a, b)


def test_packing_pickles_fewer_bytes_than_the_list(events: list[Event]) -> None:
    batch = events[:64]
    assert len(pickle.dumps(pack_events(batch))) < len(pickle.dumps(batch))


def test_a_journal_gives_back_its_complete_frames_and_leaves_out_a_cut_one(events: list[Event], tmp_path: Path) -> None:
    frames = [journal_frame(events[:40]), journal_frame(events[40:80])]
    path = tmp_path / "episode_0000.journal"
    path.write_bytes(frames[0] + frames[1][:-1])  # the second frame cut by a crash
    back, end = read_journal(path)
    assert end == len(frames[0]) and len(back) == 40
    for a, b in zip(events[:40], back, strict=True):
        assert_same(a, b)
    path.write_bytes(frames[0] + frames[1])
    more, end = read_journal(path, offset=end)
    assert end == path.stat().st_size and len(more) == 40


def test_a_journal_written_when_the_batches_were_a_sink_module_is_still_read(events: list[Event], tmp_path: Path) -> None:
    frame = journal_frame(events[:40])
    old = frame.replace(b"capsviz.trace.batches", b"capsviz.sinks.batches")  # same length: the frame's size holds
    assert old != frame
    path = tmp_path / "episode_0000.journal"
    path.write_bytes(old)
    back, end = read_journal(path)
    assert end == len(old) and len(back) == 40
