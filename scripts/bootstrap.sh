#!/usr/bin/env bash
# Creates (or updates) the project's virtual environment and installs capsviz into it, editable.
set -euo pipefail
venv=${1:-.venv}
if [ ! -x "$venv/bin/python" ]; then
  py=$(bash "$(dirname "$0")/find-python312.sh")
  echo "capsviz: creating $venv with $py"
  "$py" -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --upgrade pip
# One resolve for the whole stack (about 6 GB with torch's CUDA wheel; minutes on a cold pip cache).
"$venv/bin/python" -m pip install --quiet --progress-bar off -e '.[test]'
"$venv/bin/python" -c 'import capsviz, torch, rerun, viser, mujoco, lerobot; print("capsviz", capsviz.__version__, "installed; torch", torch.__version__, "rerun", rerun.__version__, "mujoco", mujoco.__version__)'
