"""``LiveSession``: the control loop at the user's pace. Steps, chunks, config changes, forcing System 2
and resets do exactly what the viser controls promise, and a reset finalises the abandoned recording."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from helpers import wait_for
from test_record import TASK, make_policy

from capsviz.apps.session import LiveSession
from capsviz.caps import CapsInputError, preset


@pytest.fixture(scope="module")
def policy():
    return make_policy()


@pytest.fixture
def running(policy) -> Iterator[Callable[..., LiveSession]]:
    stop = threading.Event()
    threads: list[threading.Thread] = []

    def start(config=None, sinks=(), **kwargs) -> LiveSession:
        session = LiveSession(TASK, policy, config or preset("caps_always", n_mcmc=3), speed=0.0, sinks=sinks,
                              lookahead=False, **kwargs)  # fmt: skip
        session.playing = False
        thread = threading.Thread(target=session.run, kwargs={"should_stop": stop.is_set}, daemon=True)
        thread.start()
        threads.append(thread)
        return session

    yield start
    stop.set()
    for thread in threads:
        thread.join(timeout=30)


def idle(session: LiveSession) -> bool:
    return session._pending_steps == 0 and not session._pending_chunk


def test_step_takes_exactly_the_steps_asked_for(running) -> None:
    session = running()
    session.request_step(3)
    wait_for(lambda: session.step_count == 3 and idle(session))
    looked = session.idle_passes
    wait_for(lambda: session.idle_passes >= looked + 2)  # the loop came round twice more with nothing to do ...
    assert session.step_count == 3 and not session.playing  # ... and took no other step


def test_step_chunk_stops_at_the_end_of_the_chunk(running) -> None:
    session = running()
    session.request_step(1)
    wait_for(lambda: session.step_count == 1 and idle(session))
    session.request_chunk()
    wait_for(lambda: idle(session))
    chunk = session.trace.chunks[-1]
    assert session.step_count == chunk.step + len(chunk.actions)  # the whole chunk, no more
    assert session.loop.chunk_boundary


def test_config_changes_apply_from_the_next_decision(running) -> None:
    session = running(preset("caps", gamma=100.0, n_mcmc=3))  # gamma above any entropy: System 1 only
    session.request_chunk()
    wait_for(lambda: session.step_count > 0 and idle(session))
    assert not session.trace.chunks[-1].gate_fired
    session.set_config(gate="always", n_mcmc=4)
    session.request_chunk()
    wait_for(lambda: len(session.trace.chunks) == 2 and idle(session))
    last = session.trace.chunks[-1]
    assert last.gate_fired and len(last.cut) == 4


def test_a_bad_config_value_is_refused_and_nothing_changes(running) -> None:
    session = running()
    before = session.config
    with pytest.raises(CapsInputError, match="alpha"):
        session.set_config(alpha=0.5)
    assert session.config == before


def test_force_system2_runs_it_on_the_next_chunk_only(running) -> None:
    session = running(preset("caps", gate="never", n_mcmc=3))
    session.force_system2()
    session.request_chunk()
    wait_for(lambda: session.step_count > 0 and idle(session))
    session.request_chunk()
    wait_for(lambda: len(session.trace.chunks) == 2 and idle(session))
    first, second = session.trace.chunks
    assert first.gate_fired and len(first.cut) == 3
    assert not second.gate_fired


def test_method_switch_keeps_gamma_and_n(running) -> None:
    session = running(preset("caps", gamma=0.7, n_mcmc=6))
    cfg = session.set_method("best_of_n")
    assert (cfg.method, cfg.gate, cfg.gamma, cfg.n_mcmc) == ("best_of_n", "always", 0.7, 6)


@pytest.mark.slow
def test_switching_to_gated_caps_calibrates_gamma_as_record_and_live_do(running, policy) -> None:
    from capsviz.apps.evaluate import with_calibrated_gamma

    session = running()  # caps_always: gate "always", gamma 1.0 (never calibrated)
    assert session.config.gamma == 1.0
    cfg = session.set_method("caps")
    expected, calibrated = with_calibrated_gamma(TASK, policy, preset("caps", n_mcmc=3))  # record's and live's step
    assert calibrated and cfg.gate == "mean_entropy" and cfg.gamma == expected.gamma != 1.0
    assert "calibrated" in session.calibration_note
    session.set_method("caps_always")
    assert session.config.gate == "always"
    again = session.set_method("caps")  # back again: the gamma calibrated before, with no second calibration
    assert again.gamma == expected.gamma and "calibrated or set before" in session.calibration_note


def test_a_gamma_given_at_the_start_is_kept_across_method_switches(running) -> None:
    session = running(preset("caps", gamma=0.7, n_mcmc=3), gammas={"mean_entropy": 0.7})
    session.set_method("caps_always")
    assert session.set_method("caps").gamma == 0.7 and not session.needs_calibration(method="caps")


def test_force_system2_is_refused_under_greedy_which_runs_no_system2(running) -> None:
    session = running(preset("greedy"))
    assert not session.system2_possible
    assert session.force_system2() is False
    session.request_chunk()
    wait_for(lambda: session.step_count > 0 and idle(session))
    assert not session.trace.chunks[-1].gate_fired and len(session.trace.chunks[-1].cut) == 0


def test_reset_starts_the_seed_and_finalises_the_abandoned_recording(running, tmp_path: Path) -> None:
    import rerun as rr
    from rerun.chunk import RrdReader

    from capsviz.sinks import APPLICATION_ID, RerunSink

    def open_recording(e):
        rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"ep{e.episode}")
        rec.set_sinks(rr.FileSink(str(tmp_path / f"episode_{e.episode:04d}.rrd")))
        return rec

    sink = RerunSink(open_recording)
    session = running(sinks=[sink], interrupt=sink.interrupt)
    session.request_step(2)
    wait_for(lambda: session.step_count == 2 and idle(session))
    session.reset(41)
    session.request_step(1)
    wait_for(lambda: session.trace.started.seed == 41 and session.step_count == 1 and idle(session))
    assert sink.open_episodes == 1  # the abandoned episode's recording is closed, the new one open
    props = RrdReader(tmp_path / "episode_0000.rrd").stream().collect().reader(index=None, contents=["/__properties/**"]).to_pandas()
    assert "reset to seed 41" in props["property:outcome:interrupted"][0][0]
    sink.close()


@pytest.mark.parametrize("host", ["127.0.0.1", "0.0.0.0"])
def test_the_viser_view_binds_to_loopback_unless_asked_and_warns_when_exposed(policy, host: str) -> None:
    import socket

    from test_live import free_port

    from capsviz.apps.live import start_live

    lines: list[str] = []
    port = free_port()
    app = start_live(TASK, policy, preset("caps"), rerun_viewer=False, record_dir=None, viser_port=port, host=host,
                     paused=True, print_fn=lines.append)  # fmt: skip
    try:
        warned = [line for line in lines if "no authentication" in line]
        assert bool(warned) == (host == "0.0.0.0")
        with socket.create_connection(("127.0.0.1", app.server.get_port()), timeout=5):
            pass  # reachable on loopback either way
        assert _listening_addresses(app.server.get_port()) == ({"127.0.0.1"} if host == "127.0.0.1" else {"0.0.0.0"})
    finally:
        app.close()


def _listening_addresses(port: int) -> set[str]:
    """Local addresses of the IPv4 TCP sockets listening on ``port`` (from /proc/net/tcp)."""
    found = set()
    with open("/proc/net/tcp") as f:
        next(f)
        for line in f:
            local, state = line.split()[1], line.split()[3]
            address, port_hex = local.split(":")
            if state == "0A" and int(port_hex, 16) == port:
                octets = [str(int(address[i : i + 2], 16)) for i in (6, 4, 2, 0)]
                found.add(".".join(octets))
    return found
