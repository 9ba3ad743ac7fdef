#!/usr/bin/env bash
# Reproduces the shipped checkpoints in capsviz/policy/checkpoints/<task>/ from scratch (TASKS=sort for one):
# 600 expert demonstrations per task (seed 0), then training from seed 0.
# On the 2-core CPU machines of this project each training takes <= 10 minutes when the machine is quiet (1 torch thread
# is faster than 2 whenever anything else runs on the machine; see the checkpoints' README).
#
# fork: the task's scripted expert, 1500 steps, the default policy.
# sequential, stack, sort: the reactive (memoryless) tabletop expert with perturbation bursts, recording its clean
# actions; 1700 steps of a policy whose object tokens carry each block's own position and where its
# colour is named in the (compacted) instruction; peak learning rate 2e-3 for sequential and sort, 1e-3 for stack.
set -euo pipefail
cd "$(dirname "$0")/.."
data=${DATA:-/tmp/capsviz-demos}
for task in ${TASKS:-fork sequential stack sort}; do
  if [ "$task" = fork ]; then
    .venv/bin/capsviz demos --task "$task" --episodes 600 --seed 0 --out "$data/$task" --overwrite
    OMP_NUM_THREADS=1 .venv/bin/capsviz train --dataset "$data/$task" --out "capsviz/policy/checkpoints/$task" \
      --steps 1500 --batch-size 256 --seed 0 --overwrite
  else
    .venv/bin/capsviz demos --task "$task" --episodes 600 --seed 0 --out "$data/$task" --overwrite \
      --expert reactive --perturb 0.03
    lr=1e-3
    if [ "$task" = sequential ] || [ "$task" = sort ]; then lr=2e-3; fi
    OMP_NUM_THREADS=1 .venv/bin/capsviz train --dataset "$data/$task" --out "capsviz/policy/checkpoints/$task" \
      --steps 1700 --batch-size 256 --seed 0 --lr "$lr" --overwrite --object-absolute --object-words --compact-instructions
  fi
done
