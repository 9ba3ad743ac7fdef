# The two commands of the README:  `make demo` (the main job) and `make test` (the test suite).
# Both create .venv with Python >= 3.12 on first use and reinstall when pyproject.toml changes.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.capsviz-installed

.PHONY: demo test test-fast soak bench clean-venv

$(STAMP): pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh $(VENV)
	touch $(STAMP)

demo: $(STAMP)
	$(PY) app.py $(ARGS)

# The tiers (scripts/run-tests.sh): each prints its wall time and its 15 slowest tests at the end.
# test: everything, one trial per fault (CI; at most 25 min alone on 2 cores).
test: $(STAMP)
	bash scripts/install-test-deps.sh
	bash scripts/run-tests.sh full $(ARGS)

# test-fast: no browser, demo, fault-injection, Ray, study or long statistical tests (at most 5 min).
test-fast: $(STAMP)
	bash scripts/run-tests.sh fast $(ARGS)

# soak: the fault-injection and Ray fault tests with repeated trials, under CPU load (docs/reliability.md).
soak: $(STAMP)
	bash scripts/install-test-deps.sh
	bash scripts/run-tests.sh soak $(ARGS)

bench: $(STAMP)
	$(PY) -m capsviz bench decoder $(ARGS)

clean-venv:
	rm -rf $(VENV)
