"""``CapsTokenConfig``: the LeRobot config of capsviz's built-in action-token policy."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.optim.optimizers import AdamWConfig


@PreTrainedConfig.register_subclass("capsviz_token")
@dataclass
class CapsTokenConfig(PreTrainedConfig):
    """An autoregressive transformer over discretised action chunks, conditioned on the state vector and
    the instruction. Shapes are fixed by the task: ``state_dim``, ``action_dim``; a chunk is
    ``actions_per_chunk * action_dim`` tokens over ``n_bins`` bins."""

    task: str = ""
    """The capsviz task it was trained on; ``eval``, ``record`` and ``live`` refuse to run it on another
    (``capsviz.policy.checkpoints.check_policy_task``; "" = unnamed, refused by those commands)."""
    state_dim: int = 0
    action_dim: int = 0
    actions_per_chunk: int = 4
    """Actions per decoded (and executed) chunk."""
    n_bins: int = 33
    """Bins per action dimension (odd, so that 0 is a bin centre)."""
    vocabulary: list[str] = field(default_factory=list)
    """Instruction words known to the policy."""
    instruction_skip: list[str] = field(default_factory=list)
    """Words dropped from instructions before encoding (empty: every word is a token)."""
    max_instruction_len: int = 16
    """Instruction words the context holds (right-padded); ``train`` sets the task's longest instruction."""
    d_model: int = 96
    n_heads: int = 4
    n_layers: int = 3
    dropout: float = 0.0
    ee_index: int = 0
    """Index of the end effector's x in the state vector (y and z follow)."""
    object_indices: list[int] = field(default_factory=list)
    """Indices of each object's x in the state (y, z follow): one object token each (empty: none)."""
    object_words: list[str] = field(default_factory=list)
    """The instruction word naming each object (empty: none). When set, each object token also gets an
    embedding of where that word first occurs in the instruction (or that it does not occur)."""
    object_absolute: bool = False
    """Object tokens also carry the object's own position (not only its offset from the end effector)."""
    state_mean: list[float] = field(default_factory=list)
    """Normalisation of the state vector, fitted on the training set."""
    state_std: list[float] = field(default_factory=list)
    lr: float = 1e-3
    weight_decay: float = 1e-4

    def __post_init__(self) -> None:
        super().__post_init__()
        for name in ("state_dim", "action_dim", "actions_per_chunk", "n_bins", "d_model", "n_heads", "n_layers"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"CapsTokenConfig.{name} must be a positive int (got {value!r})")
        if self.d_model % self.n_heads:
            raise ValueError(f"CapsTokenConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")
        if self.object_words and len(self.object_words) != len(self.object_indices):
            raise ValueError(f"CapsTokenConfig.object_words has {len(self.object_words)} entries for {len(self.object_indices)} objects")
        for name in ("state_mean", "state_std"):
            value = getattr(self, name)
            if value and len(value) != self.state_dim:
                raise ValueError(f"CapsTokenConfig.{name} has {len(value)} entries; state_dim is {self.state_dim}")

    @property
    def chunk_len(self) -> int:
        return self.actions_per_chunk * self.action_dim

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
