"""The gate registry: every gate metric is one entry that validation, the gate, calibration and help all read."""

from __future__ import annotations

from typing import get_args

import pytest
import torch

from capsviz.caps import CapsConfig, CapsInputError, TabularTokenModel, calibrate_gamma, decode_chunk
from capsviz.caps.config import GateMetric
from capsviz.caps.gate import gate_fires
from capsviz.caps.gate_metrics import GATES, THRESHOLDED_GATES, GateSpec


def test_the_type_names_exactly_the_registered_metrics() -> None:
    assert set(get_args(GateMetric)) == set(GATES)


@pytest.mark.parametrize("name", list(GATES))
def test_each_metric_fires_by_its_registered_rule(name: str) -> None:
    spec = GATES[name]
    config = CapsConfig(gate=name, gamma=0.5, gate_rate=0.5)
    value = torch.tensor([0.2, 0.5, 0.8], dtype=torch.float64)
    expected = {
        "above_gamma": [False, False, True],
        "below_gamma": [True, False, False],
        "below_rate": [True, False, False],
        "always": [True, True, True],
        "never": [False, False, False],
    }[spec.rule]
    assert gate_fires(config, value).tolist() == expected
    assert not bool(gate_fires(config.with_(method="greedy"), value).any())  # greedy never runs System 2


@pytest.mark.parametrize("name", list(GATES))
def test_only_thresholded_metrics_calibrate(name: str) -> None:
    values = torch.linspace(0.01, 0.99, 100, dtype=torch.float64)
    if name in THRESHOLDED_GATES:
        gamma = calibrate_gamma(values, 0.2, name)
        config = CapsConfig(gate=name, gamma=gamma)
        assert float(gate_fires(config, values).double().mean()) == pytest.approx(0.2, abs=0.011)
    else:
        with pytest.raises(CapsInputError, match="thresholded"):
            calibrate_gamma(values, 0.2, name)


def test_a_metric_added_to_the_registry_is_validated_scored_and_calibrated(monkeypatch: pytest.MonkeyPatch) -> None:
    def first_entropy(entropy: torch.Tensor, greedy_logp: torch.Tensor, seeds: torch.Tensor) -> torch.Tensor:
        return entropy[:, 0]

    monkeypatch.setitem(GATES, "first_entropy", GateSpec("first_entropy", "entropy of the first token", first_entropy, "above_gamma", "nats"))
    monkeypatch.setattr("capsviz.caps.gate.THRESHOLDED_GATES", (*THRESHOLDED_GATES, "first_entropy"))
    model = TabularTokenModel.random(4, 3, torch.Generator().manual_seed(0))
    decision = decode_chunk(model, torch.zeros(8), CapsConfig(gate="first_entropy", gamma=0.0), seeds=torch.arange(8))
    torch.testing.assert_close(decision.gate_value, decision.entropy[:, 0])
    assert bool(decision.gate_fired.all())
    assert calibrate_gamma(decision.gate_value, 0.5, "first_entropy") == pytest.approx(float(decision.gate_value[0]))


def test_an_unregistered_metric_is_refused_not_scored_as_mean_entropy() -> None:
    with pytest.raises(CapsInputError, match="valid gates|must be one of"):
        CapsConfig(gate="entropy_mean")
