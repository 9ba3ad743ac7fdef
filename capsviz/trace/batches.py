"""Event batches as columns, for ``ProcessSink``'s pipe.

Pickling a list of events pickles every numpy array on its own, and a batch of the control loop's events
holds hundreds of small arrays. ``pack_events`` groups the batch by event type and turns
each array field into one array for the whole group (``np.stack``, or ``np.concatenate`` plus lengths
where the first dimension varies, as the proposals of gated and ungated chunks do), so that the pickle
holds a handful of arrays. ``unpack_events`` rebuilds the same events, in the same order.

Packing and pickling costs a fraction of pickling the list of events (``capsviz bench recording`` times
the whole hand-over).
"""

from __future__ import annotations

import dataclasses
import operator
from typing import Any

import numpy as np

_Column = np.ndarray | tuple[np.ndarray, list[int]] | list[Any]
"""One field of a group: stacked ``[n, ...]``; concatenated with each event's length; or the values as is."""

MIN_GROUP = 4
"""Smaller groups are pickled as events: turning each field into a column costs a few microseconds per
field whatever the group's size, more than pickling two or three events does."""

_FIELDS: dict[type, tuple[tuple[str, ...], operator.attrgetter]] = {}


@dataclasses.dataclass(frozen=True)
class PackedEvents:
    """A batch of events, grouped by type and stored field by field."""

    order: bytes
    """The group index of each event, in the batch's order."""
    groups: list[tuple[type, bool, list[Any]]]
    """Per group: the event class, whether it is stored as columns, and either one column per dataclass
    field (in field order) or, for a group of fewer than ``MIN_GROUP`` events, the events themselves."""


def pack_events(events: list[Any]) -> PackedEvents:
    """Group ``events`` (dataclass instances) by type; each numpy field becomes one column per group.

    A field is stacked when every event of the group has an array (of one or more dimensions) of the same
    shape and dtype, and concatenated when only the first dimension differs; any other field (numbers,
    strings, ``None``, a mix) keeps its values as they are, so every event comes back with the same types
    and values. A group of fewer than ``MIN_GROUP`` events is kept as it is.
    """
    index: dict[type, int] = {}
    members: list[list[Any]] = []
    order = bytearray()
    for event in events:
        cls = type(event)
        k = index.get(cls)
        if k is None:
            k = index[cls] = len(members)
            members.append([])
        members[k].append(event)
        order.append(k)
    groups = [(type(g[0]), True, _columns(g)) if len(g) >= MIN_GROUP else (type(g[0]), False, g) for g in members]
    return PackedEvents(bytes(order), groups)


def unpack_events(packed: PackedEvents) -> list[Any]:
    """The events ``pack_events`` was given, in their order (arrays are views of the group's columns)."""
    rows = []
    for cls, as_columns, content in packed.groups:
        if not as_columns:
            rows.append(iter(content))
            continue
        values = [_values(c) for c in content]
        names, _ = _fields(cls)
        rows.append(iter([cls(**dict(zip(names, fields))) for fields in zip(*values, strict=True)]))
    return [next(rows[k]) for k in packed.order]


def _columns(group: list[Any]) -> list[_Column]:
    names, fields_of = _fields(type(group[0]))
    values = zip(*map(fields_of, group)) if len(names) > 1 else [list(map(fields_of, group))]  # one name: no tuple
    return [_column(list(v)) for v in values]


def _fields(cls: type) -> tuple[tuple[str, ...], operator.attrgetter]:
    """The class's ``__init__`` fields in order, and a getter of their values as one tuple."""
    known = _FIELDS.get(cls)
    if known is None:
        names = tuple(f.name for f in dataclasses.fields(cls) if f.init)
        known = _FIELDS[cls] = names, operator.attrgetter(*names)
    return known


def _column(values: list[Any]) -> _Column:
    first = values[0]
    if type(first) is not np.ndarray or first.ndim == 0 or len(values) == 1:
        return values
    try:  # one pass over the group (a set comprehension: no generator to resume per value)
        kinds = {(type(v), v.dtype, v.shape) for v in values}
    except AttributeError:  # a value that is no array (None, a number)
        return values
    if len(kinds) == 1:
        return np.array(values)  # np.stack's result, faster for many small arrays
    dtype, tail = first.dtype, first.shape[1:]
    if all(t is np.ndarray and d == dtype and len(shape) == first.ndim and shape[1:] == tail for t, d, shape in kinds):
        return np.concatenate(values), [len(v) for v in values]
    return values


def _values(column: _Column) -> list[Any]:
    if isinstance(column, np.ndarray):
        return list(column)
    if isinstance(column, tuple):
        flat, lengths = column
        return np.split(flat, np.cumsum(lengths)[:-1])
    return column
