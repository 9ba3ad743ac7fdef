"""``CapsTokenConfig``: the LeRobot config of capsviz's built-in action-token policy (``TokenPolicyConfig``'s
fields with LeRobot's own, so that LeRobot can train, save and load it)."""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig

from capsviz.policy.token_policy import POLICY_TYPE, TokenPolicyConfig


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class CapsTokenConfig(PreTrainedConfig, TokenPolicyConfig):
    """``TokenPolicyConfig`` as a LeRobot ``PreTrainedConfig``, with its optimiser's settings."""

    lr: float = 1e-3
    weight_decay: float = 1e-4

    def __post_init__(self) -> None:
        PreTrainedConfig.__post_init__(self)
        TokenPolicyConfig.__post_init__(self)

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.actions_per_chunk))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.lr, weight_decay=self.weight_decay)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        return None
