#!/usr/bin/env bash
# Reproduces the shipped checkpoints in capsviz/policy/checkpoints/<task>/ from scratch:
# 600 scripted-expert demonstrations per task (seed 0), then training from seed 0.
# On the 2-core CPU machines of this project each training takes <= 10 minutes (1 torch thread
# is faster than 2 whenever anything else runs on the machine; see the checkpoints' README).
set -euo pipefail
cd "$(dirname "$0")/.."
data=${DATA:-/tmp/capsviz-demos}
for task in ${TASKS:-fork sequential stack}; do
  .venv/bin/capsviz demos --task "$task" --episodes 600 --seed 0 --out "$data/$task" --overwrite
  OMP_NUM_THREADS=1 .venv/bin/capsviz train --dataset "$data/$task" --out "capsviz/policy/checkpoints/$task" \
    --steps 1500 --batch-size 256 --seed 0 --overwrite
done
