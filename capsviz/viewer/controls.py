"""The live controls panel: play, pause, step, step one chunk, speed; alpha, gamma, N, gate and method;
"force System 2 on the next chunk"; reset with a seed. It drives anything shaped like ``Controllable``
(``capsviz.apps.session.LiveSession``)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import viser

from capsviz.caps import GATE_METRICS, PRESETS, PROPOSAL_TEMPERATURES, CapsConfig, CapsInputError, preset

SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x", "max")
"""Playback speeds, as multiples of real time (max: no pacing)."""


class Controllable(Protocol):
    config: CapsConfig
    method: str
    speed: float
    results: list[Any]
    next_seed: int

    def play(self) -> None: ...
    def pause(self) -> None: ...
    def request_step(self, n: int = 1) -> None: ...
    def request_chunk(self) -> None: ...
    def set_config(self, **changes: object) -> CapsConfig: ...
    def set_method(self, method: str) -> CapsConfig: ...
    def needs_calibration(self, *, method: str | None = None, gate: str | None = None) -> bool: ...
    def force_system2(self) -> bool: ...
    @property
    def system2_possible(self) -> bool: ...
    @property
    def calibration_note(self) -> str: ...
    def reset(self, seed: int) -> None: ...


def speed_label(speed: float) -> str:
    return "max" if speed <= 0 else f"{speed:g}x"


class LiveControls:
    """GUI folders "Run" and "CAPS" in ``server``, wired to ``session``."""

    def __init__(self, server: viser.ViserServer, session: Controllable, *, task: str,
                 describe_config: Callable[[], str] | None = None) -> None:  # fmt: skip
        """``describe_config``: markdown naming the configuration in force and its evaluated success rate."""
        self.server, self.session = server, session
        self.describe_config = describe_config
        g = server.gui
        cfg = session.config
        with g.add_folder("Run"):
            self.task_name = task
            self.task = g.add_markdown(f"**task** {task}")
            self.play = g.add_button("Play", icon=viser.Icon.PLAYER_PLAY)
            self.pause = g.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.step = g.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.step_chunk = g.add_button("Step chunk", icon=viser.Icon.PLAYER_SKIP_FORWARD)
            label = speed_label(session.speed)
            self.speed = g.add_dropdown("Speed", options=SPEEDS if label in SPEEDS else (*SPEEDS, label), initial_value=label)
            self.seed = g.add_number("Seed", initial_value=session.next_seed, min=0, step=1)
            self.reset = g.add_button("Reset with seed", icon=viser.Icon.REFRESH)
            self.summary = g.add_markdown(self.summary_markdown())
            self.evaluated = g.add_markdown(self.evaluated_markdown())
        with g.add_folder("CAPS"):
            self.method = g.add_dropdown("Method", options=tuple(PRESETS), initial_value=session.method
                                         if session.method in PRESETS else "caps")  # fmt: skip
            self.gate = g.add_dropdown("Gate metric", options=GATE_METRICS, initial_value=cfg.gate)
            self.alpha = g.add_slider("alpha", min=1.0, max=8.0, step=0.25, initial_value=min(max(cfg.alpha, 1.0), 8.0))
            self.gamma = g.add_slider("gamma", min=0.0, max=5.0, step=0.01, initial_value=min(max(cfg.gamma, 0.0), 5.0))
            self.n_mcmc = g.add_slider("N (MH steps)", min=0, max=32, step=1, initial_value=min(cfg.n_mcmc, 32))
            temps = tuple(PROPOSAL_TEMPERATURES)
            current = str(cfg.proposal_temperature)
            self.proposal = g.add_dropdown("Proposal T", options=temps if current in temps else (*temps, current), initial_value=current,
                                           hint="; ".join(f"{k}: {v}" for k, v in PROPOSAL_TEMPERATURES.items()))  # fmt: skip
            self.force = g.add_button("Force System 2 on the next chunk", icon=viser.Icon.BOLT)
            self.force_note = g.add_markdown("")
            self.note = g.add_markdown("")
            """What the last change did besides itself (a calibrated gamma, a gate metric the preset set)."""
            self.error = g.add_markdown("")
        self._syncing = False
        self.on_settings: list[Any] = []
        """Called with the method in force after every accepted settings change (the view's header follows)."""
        self._sync_force()

        self.play.on_click(lambda _: session.play())
        self.pause.on_click(lambda _: session.pause())
        self.step.on_click(lambda _: session.request_step())
        self.step_chunk.on_click(lambda _: session.request_chunk())
        self.force.on_click(lambda _: session.force_system2())
        self.reset.on_click(lambda _: session.reset(int(self.seed.value)))

        @self.speed.on_update
        def _(_: viser.GuiEvent) -> None:
            value = self.speed.value
            session.speed = 0.0 if value == "max" else float(value.removesuffix("x"))

        @self.method.on_update
        def _(_: viser.GuiEvent) -> None:
            method = self.method.value
            if self._syncing or method == session.method:
                return
            self._calibrating(session.needs_calibration(method=method), preset(method).gate)
            self._apply(lambda: session.set_method(method), preset_of=method)

        @self.gate.on_update
        def _(_: viser.GuiEvent) -> None:
            gate = self.gate.value
            if self._syncing or gate == session.config.gate:
                return
            self._calibrating(session.needs_calibration(gate=gate), gate)
            self._apply(lambda: session.set_config(gate=gate))

        @self.alpha.on_update
        def _(_: viser.GuiEvent) -> None:
            self._apply(lambda: session.set_config(alpha=float(self.alpha.value)))

        @self.gamma.on_update
        def _(_: viser.GuiEvent) -> None:
            if self._syncing or abs(float(self.gamma.value) - session.config.gamma) < 1e-12:
                return
            self._apply(lambda: session.set_config(gamma=float(self.gamma.value)))

        @self.n_mcmc.on_update
        def _(_: viser.GuiEvent) -> None:
            self._apply(lambda: session.set_config(n_mcmc=int(self.n_mcmc.value)))

        @self.proposal.on_update
        def _(_: viser.GuiEvent) -> None:
            value = self.proposal.value
            if self._syncing or value == str(session.config.proposal_temperature):
                return
            self._apply(lambda: session.set_config(proposal_temperature=value if value in PROPOSAL_TEMPERATURES else float(value)))

    def _calibrating(self, running: bool, gate: str) -> None:
        if running:
            self.note.content = f"*calibrating gamma for gate {gate} (greedy episodes; the loop waits) ...*"

    def _apply(self, change: Any, *, preset_of: str | None = None) -> None:
        """Apply a config change; show the validation error instead when it is refused."""
        old_gate = self.session.config.gate
        try:
            cfg = change()
        except CapsInputError as exc:
            self.error.content = f"**refused:** {exc}"
            self.note.content = ""
            return
        self.error.content = ""
        notes = [self.session.calibration_note] if self.session.calibration_note else []
        if preset_of is not None and cfg.gate != old_gate:
            notes.append(f"gate metric {cfg.gate}: set by the {preset_of} preset")
        self.note.content = "  \n".join(notes)
        # A method preset or a calibration may change other fields: show what is in force now.
        self._syncing = True
        try:
            if self.method.value != self.session.method and self.session.method in PRESETS:
                self.method.value = self.session.method
            if self.gate.value != cfg.gate:
                self.gate.value = cfg.gate
            if abs(self.alpha.value - cfg.alpha) > 1e-9:
                self.alpha.value = min(max(cfg.alpha, 1.0), 8.0)
            if abs(self.gamma.value - cfg.gamma) > 1e-9:
                self.gamma.value = min(max(cfg.gamma, 0.0), 5.0)
        finally:
            self._syncing = False
        self._sync_force()
        self.refresh()
        for callback in self.on_settings:
            callback(self.session.method)

    def _sync_force(self) -> None:
        possible = self.session.system2_possible
        self.force.disabled = not possible
        self.force_note.content = "" if possible else "*Force System 2 is off under greedy decoding: it runs no System 2.*"

    def summary_markdown(self) -> str:
        results = self.session.results
        wins = sum(bool(r.success) for r in results)  # None (an env without a success signal) is no win
        cfg = self.session.config
        return (f"episodes finished **{len(results)}**, success so far **{wins}/{len(results)}**  \n"
                f"in force: {self.session.method}, gate {cfg.gate}, alpha {cfg.alpha:g}, gamma {cfg.gamma:g}, N {cfg.n_mcmc}, "
                f"proposal T {cfg.proposal_temperature} = {cfg.temperature:.3g}")  # fmt: skip

    def evaluated_markdown(self) -> str:
        """Which configuration runs and its evaluated success rate (``describe_config``; "" without one)."""
        return "" if self.describe_config is None else self.describe_config()

    def show_episode(self, trace: Any) -> None:
        """Show the task and instruction of the episode that just started (an ``EpisodeTrace``)."""
        st = trace.started
        self.task.content = f"**task** {st.task}, seed {st.seed}: *{st.instruction}*"
        self.seed.value = st.seed + 1
        self.refresh()

    def refresh(self) -> None:
        self.summary.content = self.summary_markdown()
        evaluated = self.evaluated_markdown()
        if self.evaluated.content != evaluated:
            self.evaluated.content = evaluated
