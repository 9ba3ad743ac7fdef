"""Properties over large input spaces, checked with hypothesis: event batches cross the pipe unchanged, and
calibrate_gamma fires its gate on exactly the asked share of distinct values."""

from __future__ import annotations

import dataclasses
import pickle

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from capsviz.caps import CapsConfig, calibrate_gamma
from capsviz.caps.gate import gate_fires
from capsviz.trace.batches import pack_events, unpack_events


@dataclasses.dataclass(frozen=True)
class Tick:
    step: int
    values: np.ndarray
    label: str


@dataclasses.dataclass(frozen=True)
class Sparse:
    rows: np.ndarray | None
    weight: float


DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.bool_])


def arrays(min_dims: int = 0) -> st.SearchStrategy[np.ndarray]:
    return DTYPES.flatmap(lambda dtype: hnp.arrays(dtype, hnp.array_shapes(min_dims=min_dims, max_dims=3, min_side=0, max_side=4)))


EVENTS = st.one_of(
    st.builds(Tick, st.integers(-(2**62), 2**62), arrays(), st.text(max_size=4)),
    st.builds(Sparse, st.one_of(st.none(), arrays(min_dims=1)), st.floats(allow_nan=False)),
)


def assert_same(a: object, b: object) -> None:
    assert type(a) is type(b)
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert isinstance(y, np.ndarray) and (x.dtype, x.shape) == (y.dtype, y.shape), f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert type(x) is type(y) and x == y, f.name


@pytest.mark.slow
@settings(max_examples=300, deadline=None)
@given(st.lists(EVENTS, max_size=24))
def test_any_batch_of_events_comes_back_the_same_and_in_order(events: list[object]) -> None:
    back = unpack_events(pickle.loads(pickle.dumps(pack_events(events))))
    assert len(back) == len(events)
    for a, b in zip(events, back):
        assert_same(a, b)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=1, max_size=200, unique=True),
       st.floats(0.01, 0.99), st.sampled_from(["mean_entropy", "max_entropy", "min_prob"]))  # fmt: skip
def test_calibrated_gamma_fires_on_the_asked_share_of_distinct_values(values: list[float], rate: float, gate: str) -> None:
    gamma = calibrate_gamma(values, rate, gate)
    fired = gate_fires(CapsConfig(gate=gate, gamma=gamma), torch.tensor(values, dtype=torch.float64))
    assert int(fired.sum()) == min(max(round(rate * len(values)), 0), len(values))
