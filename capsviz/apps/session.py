"""``LiveSession``: the CAPS control loop run at a pace the user controls (play, pause, step, reset).

One ``ControlLoop`` per episode (batch of one). ``run`` steps it from the calling thread while playing,
or as many steps as were requested while paused; the viser controls call the other methods from their own
threads, so everything that touches the loop holds ``lock``. Config changes (alpha, gamma, N, gate,
method) apply from the next chunk decision on; ``force_system2`` makes the next decision run System 2.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from capsviz.apps.evaluate import CALIBRATION_EPISODES, TARGET_RATE, THRESHOLDED_GATES, with_calibrated_gamma
from capsviz.caps import CapsConfig, preset
from capsviz.runtime import ControlLoop, EpisodeEnded, Event
from capsviz.trace import EpisodeTrace, TraceCollector

Sink = Callable[[Event], None]


class LiveSession:
    """Episodes of ``task`` under ``config``, seeds ``first_seed``, +1, ..., stepped by ``run``.

    Args:
        sinks: trace-event sinks (the Rerun sink, say); the session adds its own ``TraceCollector``.
        episodes: stop starting new episodes after this many (None: never).
        lookahead: roll out proposals for ghost paths.
        speed: control steps per wall second, as a multiple of real time (``1 / control_dt``); 0 = as fast
            as possible.
        on_step: called (under ``lock``) after every control step with the episode's trace.
        on_episode: called (under ``lock``) when an episode starts, with its trace.
        scene: MJCF file to run the task in instead of its bundled scene (``CapsEnv``'s ``scene``).
        gammas: gamma per thresholded gate metric already known (calibrated or given by the user); a switch to
            a gated method or gate metric without one calibrates it as ``record`` and ``live`` do.
    """

    def __init__(
        self,
        task: str,
        policy: Any,  # TokenPolicy
        config: CapsConfig,
        *,
        method: str = "caps",
        policy_name: str = "",
        sinks: Sequence[Sink] = (),
        first_seed: int = 0,
        episodes: int | None = None,
        lookahead: bool = True,
        speed: float = 1.0,
        interrupt: Callable[[int, str], None] | None = None,
        scene: str | Path | None = None,
        gammas: dict[str, float] | None = None,
    ) -> None:
        self.task, self.policy, self.config, self.method, self.policy_name = task, policy, config, method, policy_name
        self.collector = TraceCollector()
        self.sinks: list[Sink] = [*sinks, self.collector]
        self.next_seed = first_seed
        self.episodes = episodes
        self.lookahead = lookahead
        self.speed = speed
        self.interrupt = interrupt
        """Called with (episode index, reason) when a running episode is abandoned (reset); sinks finalise it."""
        self.scene = scene
        self.gammas: dict[str, float] = dict(gammas or {})
        """Gate metric -> the gamma a switch to it uses (filled by calibration)."""
        self.calibration_note = ""
        """What the last switch did to gamma, for the controls panel ("" when it kept gamma)."""
        self.lock = threading.RLock()
        self.playing = True
        self.loop: ControlLoop | None = None
        self.trace: EpisodeTrace | None = None
        self.results: list[EpisodeEnded] = []
        self.on_step: list[Callable[[EpisodeTrace], None]] = []
        self.on_episode: list[Callable[[EpisodeTrace], None]] = []
        self._episode_index = 0
        self._pending_steps = 0
        self._pending_chunk = False
        self._force_next = False
        self._wake = threading.Event()
        self.idle_passes = 0
        """Times ``run`` found nothing to do and waited (a waiter can see the loop looked and took no step)."""

    # -- controls (any thread) ----------------------------------------------------------------------

    @property
    def step_count(self) -> int:
        """Control steps taken in the current episode."""
        with self.lock:
            return 0 if self.trace is None else self.trace.n_steps

    @property
    def exhausted(self) -> bool:
        """True when ``episodes`` episodes have run and no reset asked for another."""
        return self.episodes is not None and len(self.results) >= self.episodes and (self.loop is None or self.loop.done)

    def play(self) -> None:
        with self.lock:
            self.playing = True
        self._wake.set()

    def pause(self) -> None:
        with self.lock:
            self.playing = False

    def request_step(self, n: int = 1) -> None:
        """Pause, then take ``n`` control steps."""
        with self.lock:
            self.playing = False
            self._pending_steps += n
        self._wake.set()

    def request_chunk(self) -> None:
        """Pause, then step until the next chunk boundary (the end of the chunk executing now)."""
        with self.lock:
            self.playing = False
            self._pending_chunk = True
        self._wake.set()

    def set_config(self, **changes: object) -> CapsConfig:
        """Change config fields from the next decision on; raises ``CapsInputError`` for a bad value. A new
        thresholded gate metric without a new gamma gets the gamma calibrated for it (gammas are in the
        metric's units: nats or a probability)."""
        with self.lock:
            config = self.config.with_(**changes)
            self.calibration_note = ""
            if "gate" in changes and "gamma" not in changes and config.gate != self.config.gate:
                config = self._with_gamma_for_gate(config)
            if "gamma" in changes and config.gate in THRESHOLDED_GATES:
                self.gammas[config.gate] = config.gamma
            self._use(config, self.method)
            return self.config

    def set_method(self, method: str) -> CapsConfig:
        """Switch to a method preset, keeping N and the proposal temperature; a preset gated on a threshold gets the gamma calibrated for
        its gate metric (as ``record`` and ``live`` calibrate it when no ``--gamma`` is given), others keep gamma."""
        with self.lock:
            config = preset(method, gamma=self.config.gamma, n_mcmc=self.config.n_mcmc, proposal_temperature=self.config.proposal_temperature)
            self.calibration_note = ""
            config = self._with_gamma_for_gate(config)
            self._use(config, method)
            return self.config

    def needs_calibration(self, *, method: str | None = None, gate: str | None = None) -> bool:
        """Whether switching to ``method`` (a preset) or to ``gate`` would run a calibration first."""
        config = preset(method) if method is not None else self.config.with_(gate=gate or self.config.gate)
        return config.method != "greedy" and config.gate in THRESHOLDED_GATES and config.gate not in self.gammas

    def _with_gamma_for_gate(self, config: CapsConfig) -> CapsConfig:
        if config.method == "greedy" or config.gate not in THRESHOLDED_GATES:
            return config
        if config.gate not in self.gammas:
            # Under the lock: the loop waits, and the policy is never run from two threads at once.
            calibrated, _ = with_calibrated_gamma(self.task, self.policy, config, self.scene)
            self.gammas[config.gate] = calibrated.gamma
            self.calibration_note = (f"gamma {calibrated.gamma:.4g} calibrated for gate {config.gate}: it fires on "
                                     f"{TARGET_RATE:.0%} of the chunks of {CALIBRATION_EPISODES} greedy episodes")  # fmt: skip
        else:
            self.calibration_note = f"gamma {self.gammas[config.gate]:.4g} for gate {config.gate} (calibrated or set before)"
        return replace(config, gamma=self.gammas[config.gate])

    def _use(self, config: CapsConfig, method: str) -> None:
        self.config, self.method = config, method
        if self.loop is not None:
            self.loop.config, self.loop.method = self.config, self.method

    @property
    def system2_possible(self) -> bool:
        """False under greedy decoding, which runs no System 2 whatever the gate says."""
        return self.config.method != "greedy"

    def force_system2(self) -> bool:
        """Run System 2 on the next chunk decision whatever the gate says; False (and nothing changes) under
        greedy decoding, which runs no System 2."""
        with self.lock:
            if not self.system2_possible:
                return False
            if self.loop is not None and not self.loop.done:
                self.loop.force_system2 = True
            else:
                self._force_next = True
            return True

    def reset(self, seed: int) -> None:
        """Abandon the running episode (its recording is finalised as interrupted) and start seed ``seed``."""
        with self.lock:
            if self.loop is not None and not self.loop.done:
                if self.interrupt is not None:
                    self.interrupt(self._episode_index - 1, f"reset to seed {seed} by the user")
                self.loop.close()  # its environments (a finished loop has closed them already)
            self.loop = None
            self.next_seed = seed
            if self.episodes is not None:
                self.episodes = max(self.episodes, len(self.results) + 1)
            self._start_episode()
        self._wake.set()

    # -- the loop (one thread) ----------------------------------------------------------------------

    def _start_episode(self) -> None:
        seed = self.next_seed
        self.next_seed += 1
        self.loop = ControlLoop(self.task, self.policy, self.config, [seed], first_index=self._episode_index, sinks=self.sinks,
                                method=self.method, policy_name=self.policy_name, lookahead=self.lookahead, scene=self.scene)  # fmt: skip
        if self._force_next:
            self.loop.force_system2, self._force_next = True, False
        self._episode_index += 1
        self.trace = self.collector.traces[self.loop.episode_ids[0]]
        for callback in self.on_episode:
            callback(self.trace)

    def step_once(self) -> bool:
        """Take one control step (starting the next episode when needed); False when nothing is left to run."""
        with self.lock:
            if self.loop is None or self.loop.done:
                if self.exhausted:
                    return False
                self._start_episode()
            assert self.loop is not None and self.trace is not None
            for ended in self.loop.step():
                self.results.append(ended)
            for callback in self.on_step:
                callback(self.trace)
            return True

    def run(self, should_stop: Callable[[], bool] = lambda: False, on_idle: Callable[[], None] | None = None) -> None:
        """Step while playing (paced by ``speed``) or while steps are requested, until ``should_stop()``.

        ``on_idle`` is called once each time the session runs out of episodes to play (it keeps serving).
        """
        deadline = time.monotonic()
        while not should_stop():
            with self.lock:
                chunk_wanted = self._pending_chunk
                wanted = self.playing or self._pending_steps > 0 or chunk_wanted
                control_dt = self.trace.started.control_dt if self.trace is not None else 0.05
                if wanted and self.exhausted:  # every episode ran: stop and wait for a reset
                    self.playing, self._pending_steps, self._pending_chunk = False, 0, False
                    if on_idle is not None:
                        on_idle()
                    continue
            if not wanted:
                self.idle_passes += 1
                self._wake.wait(0.05)
                self._wake.clear()
                deadline = time.monotonic()
                continue
            self.step_once()
            with self.lock:
                if self._pending_steps > 0:
                    self._pending_steps -= 1
                elif chunk_wanted and self.loop is not None and (self.loop.done or self.loop.chunk_boundary):
                    self._pending_chunk = False
                playing, speed = self.playing, self.speed
            if playing and speed > 0:
                deadline = max(deadline + control_dt / speed, time.monotonic() - control_dt)
                delay = deadline - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
