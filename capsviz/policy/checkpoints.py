"""The trained checkpoints shipped in the repository, and loading any checkpoint folder with clear errors."""

from __future__ import annotations

from pathlib import Path

CHECKPOINTS_DIR = Path(__file__).resolve().parent / "checkpoints"
"""``capsviz/policy/checkpoints/<task>/`` holds ``config.json`` and ``model.safetensors`` per bundled task."""


class CheckpointError(FileNotFoundError):
    """A checkpoint folder is missing, incomplete or unreadable, or holds a policy for another task."""


class CheckpointTaskError(CheckpointError):
    """A checkpoint loads but was trained for another task (or another state, action or instruction shape)."""


def bundled_checkpoint(task: str) -> Path:
    """Folder of the shipped checkpoint for ``task``."""
    return CHECKPOINTS_DIR / task


def load_policy(path_or_task: str | Path, device: str = "cpu", task: str | None = None):  # -> TokenPolicy
    """Load a ``TokenPolicy`` from a checkpoint folder, or the shipped one for a task name (without LeRobot).

    Args:
        task: when given, the task the policy is to run; a policy trained for another one is refused
            (``check_policy_task``).

    Raises:
        CheckpointError: naming the folder or file that is missing or broken, and what to do.
        CheckpointTaskError: the policy was trained for another task than ``task``.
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
    from safetensors.torch import load_model

    from capsviz.policy.token_policy import TokenPolicy, TokenPolicyConfig

    try:
        policy = TokenPolicy(TokenPolicyConfig.from_json(path / "config.json"))
        load_model(policy, path / "model.safetensors", strict=True, device=device)
        policy.to(device)
    except Exception as exc:  # json, safetensors and torch raise many types; name the file instead
        raise CheckpointError(f"could not load the checkpoint in {path}: {exc}") from exc
    check_finite_weights(policy, path)
    if task is not None:
        check_policy_task(policy, task, path)
    return policy.eval()


def check_finite_weights(policy, folder: str | Path) -> None:  # policy: torch.nn.Module
    """Refuse a policy with a NaN or infinite weight (a diverged or corrupted training run): it would decide
    from NaN logits at the first chunk.

    Raises:
        CheckpointError: naming ``folder`` and the first bad tensor.
    """
    import torch

    for name, tensor in [*policy.named_parameters(), *policy.named_buffers()]:
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            raise CheckpointError(f"checkpoint {folder} has NaN or infinite weights (first in {name}); "
                                  "retrain it with `capsviz train` or pass another --policy")  # fmt: skip


def check_policy_task(policy, task: str, folder: str | Path) -> None:  # policy: TokenPolicy
    """Refuse a policy that cannot run ``task``: one that does not name its task (``config.task`` empty) or
    was trained for another, or one whose state or action size differs from the task's or whose
    instruction length is shorter than the task's longest instruction.

    Raises:
        CheckpointTaskError: naming ``folder``, the two tasks (or sizes) and the options that fix it.
        UnknownTaskError: ``task`` is not a registered task.
    """
    from capsviz.envs import env_class

    env = env_class(task)
    config = policy.config
    fix = f"pass --policy with a {task} checkpoint or --task {config.task or '<its task>'}"
    if not config.task:
        raise CheckpointTaskError(f"checkpoint {folder} does not say which task it was trained for (no \"task\" in its "
                                  f"config.json); if it is a {task} policy, add \"task\": \"{task}\" there")  # fmt: skip
    if config.task != task:
        raise CheckpointTaskError(f"checkpoint {folder} was trained for task {config.task!r}, not {task!r}; {fix}")
    if (config.state_dim, config.action_dim) != (env.state_dim, env.action_dim):
        raise CheckpointTaskError(f"checkpoint {folder} takes {config.state_dim} state and {config.action_dim} action dimensions, task {task!r} has {env.state_dim} and {env.action_dim}; {fix}")
    tokenizer = policy.instruction_tokenizer
    longest = max(env.INSTRUCTIONS, key=lambda text: len(tokenizer.words_of(text)))
    if len(tokenizer.words_of(longest)) > tokenizer.max_len:
        raise CheckpointTaskError(f"checkpoint {folder} reads instructions of at most {tokenizer.max_len} words, task {task!r} has {longest!r}; {fix}")
