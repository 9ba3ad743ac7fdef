# The two commands of the README:  `make demo` (the main job) and `make test` (the test suite).
# Both create .venv with Python >= 3.12 on first use and reinstall when pyproject.toml changes.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.capsviz-installed

.PHONY: demo test test-fast bench clean-venv

$(STAMP): pyproject.toml scripts/bootstrap.sh
	bash scripts/bootstrap.sh $(VENV)
	touch $(STAMP)

demo: $(STAMP)
	$(PY) app.py $(ARGS)

test: $(STAMP)
	bash scripts/install-test-deps.sh
	$(PY) -m ruff check capsviz tests scripts app.py
	$(PY) -m ruff format --check capsviz tests scripts app.py
	$(PY) -m mypy
	$(PY) -m pytest -q $(ARGS)

# The suite without its browser and whole-demo tests (`make test` still runs everything).
test-fast: $(STAMP)
	$(PY) -m ruff check capsviz tests scripts app.py
	$(PY) -m ruff format --check capsviz tests scripts app.py
	$(PY) -m mypy
	$(PY) -m pytest -q -m "not slow and not browser" $(ARGS)

bench: $(STAMP)
	$(PY) -m capsviz bench decoder $(ARGS)

clean-venv:
	rm -rf $(VENV)
