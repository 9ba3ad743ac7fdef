# Local hooks: the same checks as `make test` runs before the suite, from the project's own venv (no downloads).
#   .venv/bin/pip install pre-commit && .venv/bin/pre-commit install
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check
        language: system
        types: [python]
      - id: mypy
        name: mypy (capsviz, as pyproject's [tool.mypy] says)
        entry: .venv/bin/mypy
        language: system
        pass_filenames: false
        types: [python]
