"""Read the Rerun web viewer's own state from a Playwright page: which recordings it holds, which one it shows,
and the time range of each recording's timelines.

The page served by ``rr.serve_web_viewer`` keeps its ``WebHandle`` in a local variable; wrapping the prototype
method its panic watchdog calls every second captures it. ``WebHandle.viewer_state()`` returns the viewer-control
``ViewerState`` protobuf message (the one ``rerun.experimental.ViewerClient.get_state`` reads from a native
viewer), decoded here with a plain wire-format reader: field 1 location, 2 active store id, 3 recordings (each:
1 store id, 2 timelines with 1 name, 3 range with 1 start and 2 end, 4 location).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

_HOOK = """() => {
  const proto = wasm_bindgen.WebHandle.prototype;
  if (!proto.__capsvizHooked) {
    const original = proto.has_panicked;
    proto.has_panicked = function () { window.__capsvizRerun = this; return original.call(this); };
    proto.__capsvizHooked = true;
  }
}"""
_STATE = "() => { try { return Array.from(window.__capsvizRerun.viewer_state()); } catch (e) { return null; } }"


@dataclass
class ViewerState:
    active: str | None
    """Store id (``Recording:<app id>:<recording id>``) of the recording shown."""
    timelines: dict[str, dict[str, tuple[int, int]]] = field(default_factory=dict)
    """Store id -> timeline name -> (first, last) time it holds; a timeline with no data yet is absent."""


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        byte = buf[i]
        i += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, i


def _fields(buf: bytes) -> list[tuple[int, Any]]:
    """One level of a protobuf message: (field number, int or bytes)."""
    out, i = [], 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 2:
            n, i = _varint(buf, i)
            value, i = buf[i : i + n], i + n
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            value, i = buf[i : i + size], i + size
        else:
            raise ValueError(f"unexpected protobuf wire type {wire}")
        out.append((number, value))
    return out


def parse_state(buf: bytes) -> ViewerState:
    top = _fields(buf)
    active = next((v.decode() for n, v in top if n == 2), None)
    state = ViewerState(active)
    for number, recording in top:
        if number != 3:
            continue
        parts = _fields(recording)
        store = next(v.decode() for n, v in parts if n == 1)
        lines: dict[str, tuple[int, int]] = {}
        for n, timeline in parts:
            if n != 2:
                continue
            t = dict(_fields(timeline))
            if 3 not in t:
                continue  # no data on this timeline yet
            name = dict(_fields(t[1]))[1].decode()
            bounds = dict(_fields(t[3]))  # proto3 leaves a 0 out
            lines[name] = (bounds.get(1, 0), bounds.get(2, 0))
        state.timelines[store] = lines
    return state


def hook(page: Any, timeout_ms: float = 120_000) -> None:
    """Capture the viewer's ``WebHandle`` once its wasm has loaded."""
    page.wait_for_function("() => typeof wasm_bindgen !== 'undefined' && !!wasm_bindgen.WebHandle", timeout=timeout_ms)
    page.evaluate(_HOOK)
    page.wait_for_function("() => !!window.__capsvizRerun", timeout=timeout_ms)


def read_state(page: Any) -> ViewerState | None:
    """The viewer's state now, or None while it is busy painting a frame (it refuses then)."""
    raw = page.evaluate(_STATE)
    return None if raw is None else parse_state(bytes(raw))


def wait_for_state(page: Any, condition: Any, *, timeout: float, what: str) -> ViewerState:
    """Poll the viewer's state until ``condition(state)`` holds (or fail after ``timeout`` seconds)."""
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        state = read_state(page)
        if state is not None:
            last = state
            if condition(state):
                return state
        time.sleep(0.25)  # poll interval
    raise AssertionError(f"timed out after {timeout} s waiting for {what}; last state: {last}")
