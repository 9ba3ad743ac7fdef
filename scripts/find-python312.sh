#!/usr/bin/env bash
# Prints the path of a Python >= 3.12 interpreter, or explains how to get one and exits 1.
# Order: $PYTHON, python3.12/python3.13 on PATH, python3 if new enough, any pyenv 3.12/3.13 install.
set -u
ok() { "$@" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; }
for cand in ${PYTHON:-} python3.12 python3.13 python3; do
  [ -n "$cand" ] || continue
  path=$(command -v "$cand" 2>/dev/null) || continue
  if ok "$path"; then "$path" -c 'import sys; print(sys.executable)'; exit 0; fi
done
if command -v pyenv >/dev/null 2>&1; then
  for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.1[23]\.[0-9]+$' | sort -V); do
    path="$(pyenv root)/versions/$v/bin/python"
    if ok "$path"; then echo "$path"; exit 0; fi
  done
fi
echo "capsviz needs Python >= 3.12 (lerobot 0.6.1 requires it) and none was found." >&2
echo "Install one (e.g. 'pyenv install 3.12' or your OS package python3.12), or set PYTHON=/path/to/python3.12." >&2
exit 1
