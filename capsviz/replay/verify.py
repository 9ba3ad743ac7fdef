"""``verify``: re-run a recorded episode and compare it with its recording, bit for bit.

The episode is reset with its seed and driven by its recorded decisions (the executed chunks); at every
chunk the MuJoCo integration state must equal the recorded one, and after every step the body poses, the
end effector, the action and the observation must equal the recorded values (as the recording stores them:
float32 poses). With the policy, every chunk is also decided again from its recorded observation with its
recorded decoder seed and settings, and the decision (executed and greedy tokens, gate, System 2's
proposals and verdicts) must be the recorded one: bit for bit when it is decided with the settings the
recording stores (``capsviz.runtime.determinism``), its floats within ``FLOAT_TOLERANCE`` otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from capsviz.replay.recorded import Recorded
from capsviz.runtime.events import ChunkDecided, StepTaken
from capsviz.trace.episode import TraceCollector


@dataclass
class VerifyReport:
    """What ``verify`` compared and the first differences it found (empty: reproduced)."""

    steps: int = 0
    """Control steps compared."""
    chunks: int = 0
    """Chunk states compared."""
    decisions: int = 0
    """Decisions decided again and compared (0 without the policy)."""
    mismatches: list[str] = field(default_factory=list)
    """One line per difference (at most ``MAX_MISMATCHES``)."""

    @property
    def ok(self) -> bool:
        return not self.mismatches


MAX_MISMATCHES = 10
FLOAT_TOLERANCE = 1e-5
"""Largest difference of a decision's floats (entropies, gate value, log-probabilities) decided again under
other settings than the recording's (thread count, batch size, device), absolute and relative."""


def verify(rec: Recorded, *, policy=None, exact: bool = True) -> VerifyReport:  # policy: TokenPolicy | None
    """Re-run ``rec`` with its recorded decisions (and decide them again when ``policy`` is given: their
    floats bit for bit when ``exact``, within ``FLOAT_TOLERANCE`` otherwise)."""
    report = VerifyReport()
    replayed = _replay(rec)
    _compare_run(rec, replayed, report)
    if policy is not None:
        _compare_decisions(rec, policy, report, exact)
    return report


def _replay(rec: Recorded):  # -> EpisodeTrace
    from capsviz.runtime.loop import ControlLoop

    started = rec.trace.started
    collector = TraceCollector(source="replay")
    loop = ControlLoop(rec.task, None, rec.config_at(0)[1], [rec.seed], first_index=started.episode, sinks=[collector],
                       method=started.method, scene=rec.scene, scripts=[rec.script(len(rec.chunks))])  # fmt: skip
    recorded_steps = rec.trace.n_steps
    # No decision beyond the recorded ones: stop at the last recorded step, or where the replay ends.
    while not loop.done and loop.stats[0]["steps"] < recorded_steps and loop.stats[0]["chunks"] <= len(rec.chunks):
        if not loop.queue[0] and loop.stats[0]["chunks"] == len(rec.chunks):
            break
        loop.step()
    loop.close()
    return collector.traces[started.episode]


def _compare_run(rec: Recorded, replayed, report: VerifyReport) -> None:
    note = report.mismatches.append
    recorded = rec.trace
    if replayed.started.instruction != recorded.started.instruction:
        note(f"instruction: replayed {replayed.started.instruction!r}, recorded {recorded.started.instruction!r}")
    for a, b in zip(replayed.chunks, recorded.chunks):
        report.chunks += 1
        if a.sim_state is None or b.sim_state is None:
            note(f"chunk {b.chunk} (step {b.step}): no MuJoCo state {'replayed' if a.sim_state is None else 'recorded'}")
        elif not np.array_equal(a.sim_state, b.sim_state):
            diff = np.abs(a.sim_state - b.sim_state)
            note(f"chunk {b.chunk} (step {b.step}): MuJoCo state differs ({int((diff > 0).sum())} of {diff.size} values, "
                 f"up to {diff.max():.3g})")  # fmt: skip
        if a.step != b.step:
            note(f"chunk {b.chunk}: starts at step {a.step} in the replay, {b.step} in the recording")
    for x, y in zip(replayed.steps, recorded.steps):
        report.steps += 1
        for what in _step_differences(x, y):
            note(f"step {y.step}: {what}")
        if len(report.mismatches) >= MAX_MISMATCHES:
            return
    if replayed.n_steps != recorded.n_steps:
        note(f"the replay ran {replayed.n_steps} steps, the recording {recorded.n_steps}")
    if recorded.ended is not None:
        if replayed.ended is None:
            note(f"the recorded episode ended after {recorded.ended.steps} steps; the replay had not ended")
        elif replayed.ended.success != recorded.ended.success:
            note(f"outcome: replayed success={replayed.ended.success}, recorded success={recorded.ended.success}")
    del report.mismatches[MAX_MISMATCHES:]


def _step_differences(a: StepTaken, b: StepTaken) -> list[str]:
    """Differences of a replayed step ``a`` from its recording ``b``, at the recording's precision."""
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731 - poses are recorded as float32
    out = []
    if not np.array_equal(f32(a.action), f32(b.action)):
        out.append("action differs")
    if not np.array_equal(f32(a.state), f32(b.state)):
        out.append("observation state differs")
    if not np.array_equal(f32(a.ee_pos), f32(b.ee_pos)):
        out.append(f"end effector at {np.round(a.ee_pos, 5).tolist()}, recorded {np.round(b.ee_pos, 5).tolist()}")
    pos = ~(f32(a.body_pos[1:]) == f32(b.body_pos[1:])).all(axis=1)
    quat = ~(f32(a.body_quat[1:]) == f32(b.body_quat[1:])).all(axis=1)
    for body in np.flatnonzero(pos | quat) + 1:
        out.append(f"body {body} pose differs (position by {np.abs(a.body_pos[body] - b.body_pos[body]).max():.3g} m)")
    return out


def _compare_decisions(rec: Recorded, policy, report: VerifyReport, exact: bool) -> None:
    import torch

    note = report.mismatches.append
    steps = rec.trace.steps
    for c in rec.chunks:
        if c.decoder_seed is None or c.step >= len(steps):
            continue
        _, config = rec.config_at(c.chunk)
        batch = {"observation.state": torch.as_tensor(steps[c.step].state[None]), "task": [rec.trace.started.instruction]}
        decision = policy.decide(batch, config, seeds=torch.tensor([c.decoder_seed], dtype=torch.int64))
        report.decisions += 1
        for what in _decision_differences(decision, c, exact):
            note(f"chunk {c.chunk}: decided again, {what}")
        if len(report.mismatches) >= MAX_MISMATCHES:
            break
    del report.mismatches[MAX_MISMATCHES:]


def _decision_differences(d, c: ChunkDecided, exact: bool = True) -> list[str]:  # d: ChunkDecision of one item
    def same(a: object, b: object) -> bool:
        return bool(np.array_equal(a, b) if exact else np.allclose(a, b, rtol=FLOAT_TOLERANCE, atol=FLOAT_TOLERANCE))  # type: ignore[arg-type]

    out = []
    if not np.array_equal(d.tokens[0].numpy(), c.tokens):
        out.append("the executed chunk differs")
    if not np.array_equal(d.greedy_tokens[0].numpy(), c.greedy_tokens):
        out.append("the greedy chunk differs")
    if not same(float(d.gate_value[0]), c.gate_value) or bool(d.gate_fired[0]) != c.gate_fired:
        out.append(f"gate {float(d.gate_value[0])!r} (fired {bool(d.gate_fired[0])}), recorded {c.gate_value!r} (fired {c.gate_fired})")
    if not same(d.entropy[0].numpy(), c.entropy):
        out.append("the per-token entropies differ")
    if c.gate_fired:
        trace = d.system2
        ran = (trace.cut[:, 0] >= 0).numpy()
        if not (np.array_equal(trace.proposal[ran, 0].numpy(), c.proposals) and np.array_equal(trace.cut[ran, 0].numpy(), c.cut)
                and np.array_equal(trace.accepted[ran, 0].numpy(), c.accepted)
                and same(trace.logp_new[ran, 0].numpy(), c.logp_new)):  # fmt: skip
            out.append("System 2's proposals, cuts, verdicts or log-probabilities differ")
    return out
