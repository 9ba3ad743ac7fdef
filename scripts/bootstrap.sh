#!/usr/bin/env bash
# Creates (or updates) the project's virtual environment and installs capsviz into it, editable.
set -euo pipefail
venv=${1:-.venv}
if [ ! -x "$venv/bin/python" ]; then
  # The stack is about 6.6 GB installed (torch's CUDA wheel); pip fails half-way with ENOSPC without it.
  free_kb=$(df -Pk "$(dirname "$venv")" | awk 'NR == 2 { print $4 }')
  if [ "${free_kb:-0}" -lt $((7 * 1024 * 1024)) ]; then
    echo "capsviz: $venv needs about 7 GB of free disk; $(dirname "$venv") has $((free_kb / 1024)) MB free." >&2
    echo "capsviz: free some space (old virtual environments, clones, ~/.cache/pip) and run the command again." >&2
    exit 1
  fi
  py=$(bash "$(dirname "$0")/find-python312.sh")
  echo "capsviz: creating $venv with $py"
  "$py" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
# One resolve for the whole stack (about 6 GB with torch's CUDA wheel; minutes on a cold pip cache).
"$venv/bin/python" -m pip install --quiet --progress-bar off -e '.[test]'
"$venv/bin/python" -c 'import capsviz, torch, rerun, viser, mujoco, lerobot; print("capsviz", capsviz.__version__, "installed; torch", torch.__version__, "rerun", rerun.__version__, "mujoco", mujoco.__version__)'
