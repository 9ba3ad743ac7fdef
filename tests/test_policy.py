"""The built-in policy: a LeRobot PreTrainedPolicy that trains and saves, and a plain module that loads its
checkpoints without LeRobot and decodes under CAPS."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from capsviz.caps import CapsConfig, decode_chunk
from capsviz.envs import TASKS, env_class
from capsviz.policy.checkpoints import CheckpointError, CheckpointTaskError, bundled_checkpoint, check_policy_task, load_policy
from capsviz.policy.configuration_caps_token import CapsTokenConfig
from capsviz.policy.modeling_caps_token import CapsTokenPolicy
from capsviz.policy.tokenizer import ActionTokenizer, InstructionTokenizer
from capsviz.policy.training import load_demonstrations, train


def untrained(task: str = "fork", objects: list[int] | None = None, absolute: bool = False) -> CapsTokenPolicy:
    env = env_class(task)
    vocabulary = InstructionTokenizer.from_instructions(env.INSTRUCTIONS).vocabulary
    config = CapsTokenConfig(task=task, state_dim=env.state_dim, action_dim=env.action_dim, vocabulary=vocabulary,
                             object_indices=objects or [], object_absolute=absolute,
                             object_words=["red", "green", "blue"] if absolute else [], device="cpu")  # fmt: skip
    return CapsTokenPolicy(config).eval()


def test_action_tokens_round_trip_to_bin_centres() -> None:
    tokenizer = ActionTokenizer(n_bins=33, action_dim=2, actions_per_chunk=4)
    actions = torch.rand(5, 4, 2) * 2 - 1
    tokens = tokenizer.encode(actions)
    assert tokens.shape == (5, 8) and int(tokens.min()) >= 0 and int(tokens.max()) <= 32
    assert float((tokenizer.decode(tokens) - actions).abs().max()) <= 1 / 32 + 1e-6
    assert torch.equal(tokenizer.encode(tokenizer.decode(tokens)), tokens)


def test_compact_instructions_skip_the_words_every_instruction_shares() -> None:
    instructions = env_class("sequential").INSTRUCTIONS
    common = InstructionTokenizer.common_words(instructions)
    assert common == ["bin", "block", "in", "put", "the", "then"]
    tokenizer = InstructionTokenizer([w for w in InstructionTokenizer.from_instructions(instructions).vocabulary if w not in common], 4, common)
    ids = tokenizer.encode(["put the red block in the left bin, then the blue block in the left bin"])
    assert tokenizer.words_of(instructions[0]) == ["red", "left", "green", "left"]
    assert bool((ids > 1).all()) and int(ids[0, 1]) == int(ids[0, 3])


def test_compact_instructions_keep_a_word_every_instruction_has_once_but_in_different_places() -> None:
    # each colour is named once in every instruction; where it is named is the order of the stages
    assert InstructionTokenizer.common_words(["red then blue", "blue then red"]) == ["then"]
    assert InstructionTokenizer.common_words(["put red then blue", "put blue then red", "put green then red"]) == ["put", "then"]
    assert InstructionTokenizer.common_words(env_class("sort").INSTRUCTIONS) == ["bin", "block", "in", "put", "the", "then"]


def test_instructions_become_word_ids_and_unknown_words_are_marked() -> None:
    tokenizer = InstructionTokenizer.from_instructions(["put the red block in the left bin"], max_len=10)
    ids = tokenizer.encode(["put the red block", "put the purple block"])
    assert ids.shape == (2, 10) and bool((ids[0, :4] > 1).all()) and int(ids[0, 4]) == 0
    assert int(ids[1, 2]) == 1  # "purple" is unknown


@pytest.mark.slow
@pytest.mark.parametrize(("objects", "absolute"), [(None, False), ([4, 7, 10], False), ([4, 7, 10], True)], ids=["state token", "object tokens", "object tokens with positions and mentions"])
def test_the_policy_is_a_token_model_whose_cache_matches_full_recompute(objects: list[int] | None, absolute: bool) -> None:
    policy = untrained("sequential", objects, absolute).double()
    env = env_class("sequential")
    state = torch.randn(6, env.state_dim, dtype=torch.float64)
    context = policy.make_context(state, [env.INSTRUCTIONS[i] for i in range(6)])
    context = {k: v.double() if v.is_floating_point() else v for k, v in context.items()}
    if objects:
        assert context["objects"].shape == (6, 3, 6 if absolute else 3)
        assert torch.allclose(context["objects"][:, 0, :3], (state[:, 4:7] - state[:, 0:3]).float().double() / 0.1, atol=1e-5)
        if absolute:
            assert torch.allclose(context["objects"][:, 1, 3:], state[:, 7:10].float().double() / 0.1, atol=1e-5)
            assert context["object_mentions"][0].tolist() == [3, 11, 0]  # INSTRUCTIONS[0]: "put the red ... then the green ..."
    config = CapsConfig(gate="always", n_mcmc=6)
    seeds = torch.arange(6)
    cached = decode_chunk(policy, context, config, seeds=seeds)
    uncached = decode_chunk(policy, context, config.with_(use_prefix_cache=False), seeds=seeds)
    assert torch.equal(cached.tokens, uncached.tokens) and torch.equal(cached.system2.chain, uncached.system2.chain)
    assert cached.tokens.shape == (6, policy.config.chunk_len)


@pytest.mark.slow
def test_a_few_training_steps_lower_the_loss(demo_dataset: Path, tmp_path: Path) -> None:
    torch.manual_seed(0)
    demos = load_demonstrations(demo_dataset, 4)
    policy = untrained("fork")
    batch = {"observation.state": demos.state[:128], "action": demos.actions[:128], "action_is_pad": demos.pad[:128], "task": demos.instruction[:128]}
    before, _ = policy.forward(batch)
    report = train(demo_dataset, tmp_path / "ckpt", steps=40, batch_size=64, progress=False)
    after, _ = load_policy(report.path).forward(batch)
    assert float(after.detach()) < float(before.detach()) - 0.5
    # The instruction width is the task's longest instruction ("move the puck to the green goal"): no
    # padding column, which every decision would compute and attend (masked) for nothing.
    assert load_policy(report.path).config.max_instruction_len == 7


def test_save_pretrained_and_from_pretrained_round_trip(tmp_path: Path) -> None:
    policy = untrained("stack")
    policy.save_pretrained(tmp_path / "p")
    assert json.loads((tmp_path / "p" / "config.json").read_text())["type"] == "capsviz_token"
    loaded = load_policy(tmp_path / "p")
    for (name, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name


def test_lerobot_loads_a_checkpoint_to_the_same_weights_and_decisions_as_load_policy() -> None:
    ours, lerobots = load_policy("fork"), CapsTokenPolicy.from_pretrained(bundled_checkpoint("fork")).eval()
    assert ours.state_dict().keys() == lerobots.state_dict().keys()
    assert all(torch.equal(a, lerobots.state_dict()[name]) for name, a in ours.state_dict().items())
    env = env_class("fork")()
    obs, _ = env.reset(seed=3)
    batch = {"observation.state": torch.as_tensor(obs["state"]).unsqueeze(0), "task": [env.instruction]}
    config = CapsConfig(gate="always", n_mcmc=6)
    a, b = (p.decide(batch, config, seeds=torch.tensor([7])) for p in (ours, lerobots))
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.system2.logp_new, b.system2.logp_new)


def test_running_a_shipped_policy_in_a_fresh_process_imports_no_lerobot(tmp_path: Path) -> None:
    # LeRobot's policy package costs a fresh process more than torch itself; a run needs none of it.
    code = ("import sys; from capsviz.cli import main; "
            f"rc = main(['record', '--task', 'fork', '--episodes', '1', '--out', {str(tmp_path / 'run')!r}, '--method', 'greedy', '--recorder', 'loop', '--quiet']); "
            "print(rc, sorted({m.split('.')[0] for m in sys.modules} & {'lerobot', 'transformers', 'torchvision', 'datasets'}))")  # fmt: skip
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert done.stdout.strip().splitlines()[-1] == "0 []", done.stdout + done.stderr


@pytest.mark.parametrize("task", TASKS)
def test_each_shipped_checkpoint_holds_no_padding_instruction_column(task: str) -> None:
    policy = load_policy(task)
    widths = [len(policy.instruction_tokenizer.words_of(text)) for text in env_class(task).INSTRUCTIONS]
    assert policy.config.max_instruction_len == max(widths)
    assert policy.net.context_pos.shape[0] == 1 + len(policy.config.object_indices) + max(widths)


@pytest.mark.parametrize("task", TASKS)
def test_each_shipped_checkpoint_loads_and_decodes(task: str) -> None:
    folder = bundled_checkpoint(task)
    assert (folder / "model.safetensors").stat().st_size <= 5 * 1024 * 1024
    policy = load_policy(task)
    env = env_class(task)()
    obs, _ = env.reset(seed=0)
    batch = {"observation.state": torch.as_tensor(obs["state"]).unsqueeze(0), "task": [env.instruction]}
    actions = policy.predict_action_chunk(batch)
    assert actions.shape == (1, policy.config.actions_per_chunk, env.action_dim)
    assert bool((actions.abs() <= 1).all())
    decision = policy.decide(batch, CapsConfig(gate="always", n_mcmc=4), seeds=torch.zeros(1, dtype=torch.int64))
    assert int(decision.system2.cut[:, 0].ge(0).sum()) == 4


def test_a_missing_checkpoint_names_the_folder(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match=str(tmp_path / "nope")):
        load_policy(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="has no model.safetensors"):
        load_policy(tmp_path / "half")


def test_tabletop_training_options_reach_the_saved_policy(tmp_path: Path) -> None:
    from capsviz.data import record_demos

    root = record_demos("stack", 3, tmp_path / "ds", seed=0, progress=False, expert="reactive", perturb=0.05)
    report = train(root, tmp_path / "ckpt", steps=3, batch_size=16, progress=False, object_absolute=True,
                   object_words=True, compact_instructions=True)  # fmt: skip
    policy = load_policy(report.path)
    config = policy.config
    assert config.instruction_skip == ["block", "on", "stack", "the"] and config.max_instruction_len == 2
    assert config.vocabulary == ["blue", "green", "red"] and config.object_words == ["red", "green", "blue"]
    assert config.object_absolute and config.object_indices == [4, 7, 10]
    env = env_class("stack")
    context = policy.make_context(torch.zeros(2, env.state_dim), ["stack the blue block on the red block"] * 2)
    assert context["objects"].shape == (2, 3, 6) and context["instruction"].shape == (2, 2)
    assert context["object_mentions"].tolist() == [[2, 0, 1]] * 2  # red is named second, green not, blue first
    decision = policy.decide({"observation.state": torch.zeros(2, env.state_dim), "task": ["stack the blue block on the red block"] * 2},
                             CapsConfig(gate="always", n_mcmc=3), seeds=torch.arange(2))  # fmt: skip
    assert decision.tokens.shape == (2, config.chunk_len)


@pytest.mark.parametrize("task", TASKS)
def test_each_shipped_checkpoint_passes_the_task_check_for_its_own_task(task: str) -> None:
    assert load_policy(task, task=task).config.task == task


def test_a_checkpoint_for_another_task_is_refused_naming_both_tasks_and_the_fix() -> None:
    with pytest.raises(CheckpointTaskError) as info:
        load_policy(bundled_checkpoint("stack"), task="fork")
    assert str(info.value) == (f"checkpoint {bundled_checkpoint('stack')} was trained for task 'stack', not 'fork'; "
                               "pass --policy with a fork checkpoint or --task stack")  # fmt: skip
    assert issubclass(CheckpointTaskError, CheckpointError), "the commands report it as they report CheckpointError"


def test_a_checkpoint_that_does_not_name_its_task_is_refused_with_the_fix() -> None:
    policy = untrained("stack")
    policy.config.task = ""
    with pytest.raises(CheckpointTaskError, match='does not say which task.*add "task": "stack"'):
        check_policy_task(policy, "stack", "ckpt")  # even though the shapes fit


def test_a_checkpoint_is_checked_by_its_shapes_too() -> None:
    policy = untrained("stack")
    policy.config.task = "fork"  # named as fork, shaped as stack
    with pytest.raises(CheckpointTaskError, match="takes 13 state and 4 action dimensions, task 'fork' has 5 and 2"):
        check_policy_task(policy, "fork", "ckpt")
    policy.config.task = "stack"
    policy.instruction_tokenizer.max_len = 2
    with pytest.raises(CheckpointTaskError, match="at most 2 words"):
        check_policy_task(policy, "stack", "ckpt")


def test_eval_with_a_checkpoint_for_another_task_prints_one_line_and_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    from capsviz.cli import main

    assert main(["eval", "--task", "fork", "--policy", str(bundled_checkpoint("stack")), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("capsviz eval: checkpoint ") and err.count("\n") == 1, err
    assert "trained for task 'stack', not 'fork'" in err and "--task stack" in err
