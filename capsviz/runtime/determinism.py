"""The determinism contract: what a recorded decision's floats depend on, recorded with it and restored to
decide it again.

Token choices are a function of the observation, the chunk seed and the config. The floats beside them
(per-token entropies, the gate value, System 2's log-probabilities) also depend on how torch computed them:
its CPU reductions round differently with another thread count, another device or dtype, another torch
version, and another decision batch size (each row's result depends on how many rows were decided together,
not on what the other rows held). ``DecisionSettings`` is that list; the control loop stores it in every
recording it makes (``EpisodeStarted.decided_with``), and ``replay``, ``branch`` and ``explain`` restore what
they can (``restore``) and say in one line what they cannot.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

PROPERTY_PREFIX = "decided_with_"
"""Prefix of the settings' fields in the ``capsviz`` recording property (``decided_with_threads``, ...)."""


@dataclass(frozen=True, kw_only=True)
class DecisionSettings:
    """The settings a run's decisions were made with."""

    threads: int
    """``torch.get_num_threads()`` of the deciding process."""
    device: str
    """The policy's device (``cpu``, ``cuda``)."""
    dtype: str
    """The policy's floating-point dtype (``float32``)."""
    batch: int
    """Most episodes decided together in one batched decision (1: each episode alone, as ``record`` does)."""
    torch: str
    mujoco: str
    numpy: str
    capsviz: str

    @classmethod
    def current(cls, policy: Any, batch: int) -> DecisionSettings:
        """This process's settings for ``policy`` (a ``TokenPolicy`` or anything with ``parameters()``)."""
        import mujoco
        import numpy as np
        import torch

        import capsviz

        device, dtype = "cpu", "float32"
        params = getattr(policy, "parameters", None)
        first = next(iter(params()), None) if callable(params) else None
        if first is not None:
            device, dtype = first.device.type, str(first.dtype).removeprefix("torch.")
        # plain str: torch.__version__ is a TorchVersion, which would import torch wherever the event is unpickled
        return cls(threads=torch.get_num_threads(), device=device, dtype=dtype, batch=int(batch), torch=str(torch.__version__),
                   mujoco=str(mujoco.__version__), numpy=str(np.__version__), capsviz=str(capsviz.__version__))  # fmt: skip

    def as_properties(self) -> dict[str, Any]:
        """The fields as ``capsviz`` recording-property entries (``PROPERTY_PREFIX`` + field name)."""
        return {PROPERTY_PREFIX + k: v for k, v in asdict(self).items()}

    @classmethod
    def from_properties(cls, get: Any) -> DecisionSettings | None:
        """The settings a recording stores (``get(name, default)`` reads a ``capsviz`` property field), or None
        for a recording made before they were stored or by a loop that decided nothing (a user's own loop)."""
        values = {f.name: get(PROPERTY_PREFIX + f.name, None) for f in fields(cls)}
        if any(v is None for v in values.values()):
            return None
        v = {k: str(x) for k, x in values.items()}
        return cls(threads=int(v["threads"]), device=v["device"], dtype=v["dtype"], batch=int(v["batch"]), torch=v["torch"],
                   mujoco=v["mujoco"], numpy=v["numpy"], capsviz=v["capsviz"])  # fmt: skip


def restore(recorded: DecisionSettings | None, *, threads: int | None, device: str | None, compared: bool = True) -> tuple[str, list[str]]:
    """Set this process to decide as ``recorded`` did, except where the user asked otherwise.

    ``threads`` / ``device``: the user's ``--threads`` / ``--device`` (None: the recorded value, or 1 thread
    and the CPU for a recording that stores none). Sets torch's thread count; returns the device to load the
    policy on and one line per setting that differs from the recording, saying what that means.
    ``compared``: the decisions are compared with the recorded ones (replay); otherwise (branch, explain) only
    what can change the outcome of a recorded decision replayed is said (the device, the versions).
    """
    import torch

    notes: list[str] = []
    if recorded is None:
        torch.set_num_threads(threads or 1)
        if not compared:
            return device or "cpu", []
        return device or "cpu", ["the recording does not store the settings its decisions were made with (recorded "
                                 "before capsviz stored them): decided again at 1 thread on the CPU, its floats may differ "
                                 "in the last digits"]  # fmt: skip
    want_device = device or recorded.device
    if want_device == "cuda" and not torch.cuda.is_available():
        if device == "cuda":
            from capsviz.caps import CapsInputError

            raise CapsInputError("--device cuda: no CUDA device is available here; use --device cpu")
        want_device = "cpu"
    torch.set_num_threads(threads or recorded.threads)
    now = replace(DecisionSettings.current(None, recorded.batch), device=want_device, dtype=recorded.dtype)
    floats = ("token choices are compared exactly; the floats beside them (entropies, gate values, log-probabilities) may differ in the last digits"
              if compared else "decisions made again may differ from the recorded ones in their last digits")  # fmt: skip
    if now.threads != recorded.threads and compared:
        notes.append(f"deciding at {now.threads} torch thread(s), the recording at {recorded.threads} (--threads): {floats}")
    if now.device != recorded.device:
        notes.append(f"deciding on {now.device}, the recording on {recorded.device} (not available here): {floats}")
    if recorded.batch > 1 and compared:
        notes.append(f"the recording decided its episodes in batches of up to {recorded.batch} (the Ray backend), this "
                     f"command one at a time: {floats}")  # fmt: skip
    for name in ("torch", "mujoco", "numpy", "capsviz"):
        if getattr(now, name) != getattr(recorded, name):
            also = "; the physics may differ too" if name == "mujoco" else ""
            notes.append(f"{name} {getattr(now, name)} here, {getattr(recorded, name)} in the recording: {floats}{also}")
    return want_device, notes


def exact(recorded: DecisionSettings | None, notes: list[str]) -> bool:
    """Whether decisions decided again under ``restore``'s outcome must match their recording bit for bit."""
    return recorded is not None and not notes
