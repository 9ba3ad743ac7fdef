"""``CapsTokenPolicy``: ``TokenPolicy`` as a LeRobot ``PreTrainedPolicy``, which ``capsviz train`` trains and
saves (``save_pretrained``); running a saved one needs only ``TokenPolicy`` (``load_policy``)."""

from __future__ import annotations

from typing import Any

from lerobot.policies.pretrained import PreTrainedPolicy

from capsviz.policy.configuration_caps_token import CapsTokenConfig
from capsviz.policy.token_policy import POLICY_TYPE, TokenPolicy


class CapsTokenPolicy(TokenPolicy, PreTrainedPolicy):
    """The action-token policy with LeRobot's training and hub interface."""

    config_class = CapsTokenConfig
    name = POLICY_TYPE

    def __init__(self, config: CapsTokenConfig, **kwargs: Any) -> None:
        PreTrainedPolicy.__init__(self, config)
        self._build(config)

    def get_optim_params(self) -> dict:
        return self.parameters()
