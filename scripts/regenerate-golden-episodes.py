"""Write tests/artifacts/golden_episodes.json: what the shipped policies decide on fixed seeds, per task and method.

The golden file pins the whole pipeline (scene, policy, decoder, control loop) across sessions: a change that
alters any decision on these seeds fails tests/test_golden_episodes.py. Regenerate it only for a change that
is meant to alter decisions (a retrained checkpoint, a new scene), and say so in the commit message:

    .venv/bin/python scripts/regenerate-golden-episodes.py
    .venv/bin/python scripts/regenerate-golden-episodes.py --task sort   # only sort's entries; the others kept as they are
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ARTIFACT = Path(__file__).resolve().parent.parent / "tests" / "artifacts" / "golden_episodes.json"
TASKS = ("fork", "sequential", "stack", "sort")
SEEDS = (0, 1, 2, 3)
METHODS = {"greedy": {}, "caps_always": {"n_mcmc": 4}, "caps": {"n_mcmc": 4, "gamma": 1.0}, "smc_always": {"n_mcmc": 4}}


def golden_episodes(tasks: tuple[str, ...] = TASKS) -> dict:
    """Per task (of ``tasks``) and method: each seed's success, steps, end reason and every chunk's executed tokens
    and gate."""
    import torch

    from capsviz.caps import preset
    from capsviz.policy.checkpoints import load_policy
    from capsviz.runtime import run_episodes
    from capsviz.runtime.events import ChunkDecided

    torch.set_num_threads(1)
    doc: dict = {"seeds": list(SEEDS), "methods": METHODS, "episodes": {}}
    for task in tasks:
        policy = load_policy(task)
        for method, overrides in METHODS.items():
            chunks: dict[int, list] = {}

            def collect(event, chunks=chunks) -> None:
                if isinstance(event, ChunkDecided):
                    chunks.setdefault(event.episode, []).append({"tokens": event.tokens.tolist(), "gate_fired": bool(event.gate_fired), "gate_value": round(float(event.gate_value), 9)})

            ended = run_episodes(task, policy, preset(method, **overrides), list(SEEDS), sinks=[collect], method=method, batch_size=len(SEEDS))
            doc["episodes"][f"{task}/{method}"] = [
                {"seed": e.seed, "success": bool(e.success), "steps": e.steps,
                 "end_reason": str(e.reason.code),
                 "chunks": chunks[e.episode]}
                for e in ended
            ]  # fmt: skip
    return doc


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Regenerate tests/artifacts/golden_episodes.json.")
    parser.add_argument("--task", action="append", choices=TASKS, help="regenerate only this task's entries (repeatable); the other tasks' entries are kept as they are")
    args = parser.parse_args()
    ARTIFACT.parent.mkdir(parents=True, exist_ok=True)
    doc = golden_episodes(tuple(args.task) if args.task else TASKS)
    if args.task:  # keep every other task's entries, in TASKS order
        kept = json.loads(ARTIFACT.read_text())["episodes"]
        merged = {**{k: v for k, v in kept.items() if k.split("/")[0] not in args.task}, **doc["episodes"]}
        doc["episodes"] = dict(sorted(merged.items(), key=lambda item: TASKS.index(item[0].split("/")[0])))  # stable: methods keep their order
    lines = [json.dumps({k: v for k, v in doc.items() if k != "episodes"})[:-1] + ', "episodes": {']
    runs = list(doc["episodes"].items())
    for i, (key, episodes) in enumerate(runs):  # one line per episode, so that a diff names the episode
        lines.append(f"  {json.dumps(key)}: [")
        lines += [f"    {json.dumps(e)}{',' if j < len(episodes) - 1 else ''}" for j, e in enumerate(episodes)]
        lines.append("  ]" + ("," if i < len(runs) - 1 else ""))
    lines.append("}}")
    ARTIFACT.write_text("\n".join(lines) + "\n")
    print(f"wrote {ARTIFACT}", file=sys.stderr)
