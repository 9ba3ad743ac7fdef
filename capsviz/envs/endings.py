"""How an episode ended: a typed end reason that every task reports when its episode ends.

``EndReason`` is plain data (no MuJoCo, no numpy), so trace events, recordings and reports carry it as is.
A task detects its failure modes from the MuJoCo state when they happen (``CapsEnv.end_reason``); a failure
that ends the episode (fork's wall contact) is the reason at that step, while a failure the episode could
still recover from (a dropped block can be picked up again) is only named as the cause when the step limit
ends the episode (``ended_episode`` False).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any


class EndCode(StrEnum):
    """What ended an episode (or, at the step limit, what went wrong first and was never put right)."""

    SUCCESS = "success"
    """The instruction was fulfilled."""
    TIMEOUT = "timeout"
    """The step limit ended the episode and no task failure explains it (too slow, dithering)."""
    WALL_CONTACT = "wall_contact"
    """fork: the puck touched a wall (``subject`` names the wall geom)."""
    BLOCK_DROPPED = "block_dropped"
    """A held block was let go away from where it had to go, and stayed there."""
    MISALIGNED = "misaligned"
    """stack: the top block was put down on the bottom block, but off centre by more than the tolerance."""
    TOPPLED = "toppled"
    """stack: the tower fell or the bottom block was knocked over or pushed away."""
    WRONG_BLOCK = "wrong_block"
    """A block the instruction does not ask for was picked up (and not the one it asks for)."""
    WRONG_BIN = "wrong_bin"
    """sequential, sort: a block was put into a bin, but not the one the instruction names for it."""
    MISSED_GRASP = "missed_grasp"
    """The gripper closed on nothing (no block within reach) and the block to pick was never picked."""
    TERMINATED = "terminated"
    """An environment capsviz did not write ended the episode (gymnasium's ``terminated``) and reported no success."""
    UNKNOWN = "unknown"
    """No end reason is known (a recording made before end reasons existed, or an interrupted episode)."""


@dataclass(frozen=True)
class EndReason:
    """Why an episode ended, with the step and place where it happened."""

    code: EndCode
    text: str
    """One human sentence, e.g. ``"the puck touched the channel's left wall at step 37 (x 0.095 m, y -0.012 m)"``."""
    step: int
    """Control step (0 = the first action) whose action caused it; -1 when unknown."""
    position: tuple[float, float, float] | None = None
    """World position (m) where it happened (the contact point, the released block), when there is one."""
    subject: str = ""
    """What it happened to: a wall geom name (fork) or a block name (tabletop); "" when none."""
    ended_episode: bool = True
    """True when this reason ended the episode at ``step``; False when the step limit ended it later and
    this is the cause it names."""

    @property
    def failure(self) -> bool:
        """A known failure (neither success nor unknown)."""
        return self.code not in (EndCode.SUCCESS, EndCode.UNKNOWN)

    def short(self) -> str:
        """``code@step`` for tables, e.g. ``wall_contact@37`` (``unknown`` alone when the step is unknown)."""
        return self.code.value if self.step < 0 else f"{self.code.value}@{self.step}"

    def to_fields(self) -> dict[str, Any]:
        """Flat fields (``end_reason``, ``end_step``, ``end_text``, ``end_subject``, ``end_ended_episode``,
        ``end_position`` only when known) for the ``outcome`` recording property and results rows."""
        fields: dict[str, Any] = {"end_reason": self.code.value, "end_step": self.step, "end_text": self.text,
                                  "end_subject": self.subject, "end_ended_episode": self.ended_episode}  # fmt: skip
        if self.position is not None:
            fields["end_position"] = [float(v) for v in self.position]
        return fields

    @classmethod
    def from_fields(cls, fields: dict[str, Any]) -> EndReason:
        """The reason ``to_fields`` wrote; ``unknown`` when ``fields`` has none (an older recording) or an
        unknown code (a newer one)."""
        code = fields.get("end_reason")
        if code is None or code not in EndCode._value2member_map_:
            return unknown_reason("no end reason recorded" if code is None else f"end reason {code!r} unknown to this capsviz")
        position = fields.get("end_position")
        return cls(EndCode(code), str(fields.get("end_text") or ""), int(fields.get("end_step", -1)),
                   None if position is None else point(position),
                   str(fields.get("end_subject") or ""), bool(fields.get("end_ended_episode", True)))  # fmt: skip


def unknown_reason(text: str = "no end reason recorded") -> EndReason:
    """The reason of an episode whose end is not known (an older recording, an interrupted episode)."""
    return EndReason(EndCode.UNKNOWN, text, -1)


def point(position: Any) -> tuple[float, float, float]:
    """A ``[3]`` position (m) as ``EndReason.position`` holds it."""
    return (float(position[0]), float(position[1]), float(position[2]))


def at(position: Any) -> str:
    """``"(x 0.095 m, y -0.012 m, z 0.020 m)"`` for a ``[3]`` position (m)."""
    x, y, z = (float(v) for v in position)
    return f"(x {x:.3f} m, y {y:.3f} m, z {z:.3f} m)"
