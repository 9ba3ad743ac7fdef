#!/usr/bin/env bash
# The test tiers of the Makefile: lint, types, then pytest with the tier's markers; prints the tier's wall time
# and (pytest's --durations) the 15 slowest tests at the end.
#   full  `make test`:      every test, one trial per fault (what .ci/run runs; budget 25 min alone on 2 cores)
#   fast  `make test-fast`: no browser, demo, fault-injection, Ray, study or long statistical tests (budget 5 min)
#   soak  `make soak`:      the fault tests under CPU load (CAPSVIZ_FAULT_LOAD=1: a busy loop on every core) with
#                           repeated trials (CAPSVIZ_FAULT_TRIALS, CAPSVIZ_RAY_FAULT_TRIALS)
#   Each tier runs on two pytest-xdist workers that take whole modules (module-scoped recordings and the Ray
#   instance are made once), the modules with a slow or browser test first (tests/conftest.py).
set -uo pipefail
tier=${1:?usage: run-tests.sh full|fast|soak [pytest args...]}
shift
py=${PYTHON:-.venv/bin/python}
start=$(date +%s)
status=0
if [ "$tier" != soak ]; then
  "$py" -m ruff check capsviz tests scripts app.py || status=1
  "$py" -m ruff format --check capsviz tests scripts app.py || status=1
  "$py" -m mypy || status=1
fi
parallel=(-n 2 --dist loadfile --no-loadscope-reorder)
case "$tier" in
  full) "$py" -m pytest -q "${parallel[@]}" --durations=15 "$@" || status=1 ;;
  fast) "$py" -m pytest -q "${parallel[@]}" --durations=15 -m "not slow and not browser" "$@" || status=1 ;;
  soak) CAPSVIZ_FAULT_LOAD=1 CAPSVIZ_FAULT_TRIALS=${CAPSVIZ_FAULT_TRIALS:-5} CAPSVIZ_RAY_FAULT_TRIALS=${CAPSVIZ_RAY_FAULT_TRIALS:-3} \
          "$py" -m pytest -q -s --durations=15 tests/test_faults.py tests/test_ray_backend.py "$@" || status=1 ;;
  *) echo "run-tests.sh: unknown tier $tier (full, fast or soak)" >&2; exit 2 ;;
esac
elapsed=$(( $(date +%s) - start ))
echo "make test ($tier tier): $((elapsed / 60)) min $((elapsed % 60)) s wall, load average now $(cut -d' ' -f1-3 /proc/loadavg)"
exit $status
