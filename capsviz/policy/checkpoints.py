"""The trained checkpoints shipped in the repository, and loading any checkpoint folder with clear errors."""

from __future__ import annotations

from pathlib import Path

CHECKPOINTS_DIR = Path(__file__).resolve().parent / "checkpoints"
"""``capsviz/policy/checkpoints/<task>/`` holds ``config.json`` and ``model.safetensors`` per bundled task."""


class CheckpointError(FileNotFoundError):
    """A checkpoint folder is missing, incomplete or unreadable."""


def bundled_checkpoint(task: str) -> Path:
    """Folder of the shipped checkpoint for ``task``."""
    return CHECKPOINTS_DIR / task


def load_policy(path_or_task: str | Path, device: str = "cpu"):  # -> CapsTokenPolicy (lazy import)
    """Load a ``CapsTokenPolicy`` from a checkpoint folder, or the shipped one for a task name.

    Raises:
        CheckpointError: naming the folder or file that is missing or broken, and what to do.
    """
    path = Path(path_or_task)
    if not path.exists() and "/" not in str(path_or_task) and bundled_checkpoint(str(path_or_task)).exists():
        path = bundled_checkpoint(str(path_or_task))
    if not path.is_dir():
        raise CheckpointError(
            f"checkpoint folder {path} does not exist; pass a folder written by `capsviz train` or a bundled task "
            f"({', '.join(sorted(p.name for p in CHECKPOINTS_DIR.iterdir() if p.is_dir())) if CHECKPOINTS_DIR.exists() else 'none shipped'})"
        )
    for name in ("config.json", "model.safetensors"):
        if not (path / name).is_file():
            raise CheckpointError(f"checkpoint {path} has no {name}; re-run `capsviz train` to write a complete checkpoint")
    from capsviz.policy.modeling_caps_token import CapsTokenPolicy

    try:
        from capsviz.policy.configuration_caps_token import CapsTokenConfig

        config = CapsTokenConfig.from_pretrained(path)
        config.device = device
        policy = CapsTokenPolicy.from_pretrained(path, config=config, strict=True)
    except Exception as exc:  # lerobot/draccus/safetensors raise many types; name the file instead
        raise CheckpointError(f"could not load the checkpoint in {path}: {exc}") from exc
    return policy.eval()
