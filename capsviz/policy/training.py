"""Train a ``CapsTokenPolicy`` on a LeRobot dataset of demonstrations (``capsviz train``).

The dataset is read once with ``LeRobotDataset`` into memory (these datasets are a few MB), each frame
paired with its next ``actions_per_chunk`` actions (padded past the episode's end, and masked in the
loss). Training is deterministic given ``seed`` on one machine kind.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from capsviz.policy.configuration_caps_token import CapsTokenConfig
from capsviz.policy.modeling_caps_token import CapsTokenPolicy


@dataclass(frozen=True)
class Demonstrations:
    """Frames of a dataset with their action chunks."""

    state: torch.Tensor
    """``[N, state_dim]`` float32."""
    actions: torch.Tensor
    """``[N, A, action_dim]`` float32: the frame's action and the A - 1 after it."""
    pad: torch.Tensor
    """``[N, A]`` bool: action past the end of the episode, or after a perturbed step (masked in the loss)."""
    instruction: list[str]
    """N instruction strings."""
    episode: torch.Tensor
    """``[N]`` int64 episode index."""
    task: str
    """capsviz task name (from the dataset's ``local/<task>`` repo id)."""
    fps: int


def load_demonstrations(dataset_dir: str | Path, actions_per_chunk: int) -> Demonstrations:
    """Read a local LeRobot v3 dataset written by ``capsviz demos``."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    root = Path(dataset_dir)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json); write one with `capsviz demos`")
    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    dataset = LeRobotDataset(meta.repo_id, root=root)
    columns = dataset.hf_dataset.with_format("torch")[:]
    state = columns["observation.state"].to(torch.float32)
    action = columns["action"].to(torch.float32)
    episode = columns["episode_index"].to(torch.int64)
    tasks = {int(index): name for name, index in zip(dataset.meta.tasks.index, dataset.meta.tasks["task_index"])}
    instruction = [tasks[int(i)] for i in columns["task_index"]]
    n = state.shape[0]
    offsets = torch.arange(actions_per_chunk)
    index = (torch.arange(n).unsqueeze(1) + offsets).clamp(max=n - 1)  # [N, A]
    pad = episode[index] != episode.unsqueeze(1)
    # past the episode's end: repeat its last action (masked in the loss anyway)
    if "action_perturbed" in columns:  # after a perturbed step, the recorded chunk did not follow from its start
        perturbed = columns["action_perturbed"].reshape(n).to(torch.bool)[index] & ~pad  # [N, A]
        after = torch.cat([torch.zeros(n, 1, dtype=torch.bool), perturbed[:, :-1].cumsum(1) > 0], dim=1)
        pad_or_cut = pad | after
    else:
        pad_or_cut = pad
    last = torch.arange(n) + (~pad).sum(1) - 1
    actions = action[torch.where(pad, last.unsqueeze(1), index)]
    return Demonstrations(state, actions, pad_or_cut, instruction, episode, _task_of(set(tasks.values()), state.shape[1], action.shape[1], root.name), int(meta.fps))


def _task_of(instructions: set[str], state_dim: int, action_dim: int, fallback: str) -> str:
    """The bundled task whose instructions and shapes match the dataset's, else ``fallback``."""
    from capsviz.envs import TASKS, env_class

    for task in TASKS:
        env = env_class(task)
        if instructions <= set(env.INSTRUCTIONS) and (env.state_dim, env.action_dim) == (state_dim, action_dim):
            return task
    return fallback


@dataclass(frozen=True)
class TrainingReport:
    path: Path
    steps: int
    seconds: float
    train_loss: float
    val_loss: float
    val_token_accuracy: float


def train(
    dataset_dir: str | Path,
    out: str | Path,
    *,
    steps: int = 3000,
    batch_size: int = 256,
    seed: int = 0,
    actions_per_chunk: int = 4,
    n_bins: int = 33,
    d_model: int = 96,
    n_layers: int = 3,
    lr: float = 1e-3,
    val_fraction: float = 0.05,
    object_tokens: bool = True,
    object_absolute: bool = False,
    object_words: bool = False,
    compact_instructions: bool = False,
    progress: bool = True,
) -> TrainingReport:
    """Train from a fixed seed and save the policy with ``save_pretrained`` into ``out``.

    ``object_tokens``: for a bundled task whose state holds objects' positions (``<name>_x/_y/_z``) and the
    end effector's (``ee_x/_y/_z``), give each object a context token of its position relative to the end
    effector (with ``object_absolute``, also its own position; with ``object_words``, an embedding of where
    the word of its name, ``red`` for ``red_x``, first occurs in the instruction, when every such word is in
    the vocabulary).

    ``compact_instructions``: drop the words that every instruction of the task has at the same positions
    (``InstructionTokenizer.common_words``): they carry nothing, and a shorter sequence trains faster."""
    from tqdm import tqdm

    from capsviz.envs import TASKS, env_class

    torch.manual_seed(seed)
    demos = load_demonstrations(dataset_dir, actions_per_chunk)
    instructions = list(env_class(demos.task).INSTRUCTIONS) if demos.task in TASKS else sorted(set(demos.instruction))
    from capsviz.policy.tokenizer import InstructionTokenizer

    skip = InstructionTokenizer.common_words(sorted(set(instructions + demos.instruction))) if compact_instructions else []
    vocabulary = [w for w in InstructionTokenizer.from_instructions(instructions + demos.instruction).vocabulary if w not in skip]
    # The instruction width is the task's longest instruction: a padding column is a context position
    # every decision computes and attends (masked) for nothing.
    reader = InstructionTokenizer(vocabulary, 0, skip)
    max_instruction_len = max(1, *(len(reader.words_of(text)) for text in set(instructions + demos.instruction)))
    episodes = demos.episode.unique()
    n_val = max(1, int(round(val_fraction * episodes.numel()))) if episodes.numel() > 1 else 0
    val_episodes = episodes[torch.randperm(episodes.numel(), generator=torch.Generator().manual_seed(seed))[:n_val]]
    is_val = torch.isin(demos.episode, val_episodes)
    train_idx, val_idx = (~is_val).nonzero().squeeze(1), is_val.nonzero().squeeze(1)
    mean = demos.state[train_idx].mean(0)
    std = demos.state[train_idx].std(0).clamp(min=1e-3)
    config = CapsTokenConfig(
        task=demos.task, state_dim=demos.state.shape[1], action_dim=demos.actions.shape[2],
        actions_per_chunk=actions_per_chunk, n_bins=n_bins, vocabulary=vocabulary, instruction_skip=skip,
        max_instruction_len=max_instruction_len, object_absolute=object_absolute, d_model=d_model,
        n_layers=n_layers, state_mean=mean.tolist(), state_std=std.tolist(), lr=lr, device="cpu",
    )  # fmt: skip
    policy = CapsTokenPolicy(config)
    if object_tokens and demos.task in TASKS:
        names = list(env_class(demos.task).STATE_NAMES)
        if "ee_x" in names:
            objects = [i for i, n in enumerate(names) if n.endswith("_x") and n != "ee_x" and names[i + 1 : i + 3] == [n[:-1] + "y", n[:-1] + "z"]]
            if objects:
                config.ee_index, config.object_indices = names.index("ee_x"), objects
                named = [names[i][:-2] for i in objects]
                if object_words and all(n in vocabulary for n in named):
                    config.object_words = named
                policy = CapsTokenPolicy(config)
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0))))
    generator = torch.Generator().manual_seed(seed)

    def batch_of(index: torch.Tensor) -> dict:
        return {
            "observation.state": demos.state[index],
            "action": demos.actions[index],
            "action_is_pad": demos.pad[index],
            "task": [demos.instruction[i] for i in index.tolist()],
        }

    start = time.perf_counter()
    running = math.nan
    bar = tqdm(range(steps), desc=f"train {demos.task}", unit="step", file=sys.stderr, disable=not progress)
    policy.train()
    for step in bar:
        index = train_idx[torch.randint(0, train_idx.numel(), (batch_size,), generator=generator)]
        loss, _ = policy.forward(batch_of(index))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optimizer.step()
        schedule.step()
        value = float(loss.detach())
        running = value if math.isnan(running) else 0.98 * running + 0.02 * value
        if step % 25 == 0 or step == steps - 1:
            bar.set_postfix(loss=f"{running:.3f}")
    policy.eval()
    val_loss, val_acc = math.nan, math.nan
    if val_idx.numel():
        with torch.no_grad():
            loss, info = policy.forward(batch_of(val_idx))
        val_loss, val_acc = float(loss), float(info["token_accuracy"]) if info else math.nan
    out = Path(out)
    policy.save_pretrained(out)
    return TrainingReport(out, steps, time.perf_counter() - start, running, val_loss, val_acc)
