# The same checks as `make lint`, run from the project's own .venv (`make setup` creates it):
# nothing is downloaded to run them. Install the hook with `.venv/bin/pre-commit install`
# if you have pre-commit, or run `make lint` by hand.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff (lint + import order)
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (whole project)
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
      - id: import-linter
        name: import-linter (the rooms' import rules)
        entry: .venv/bin/lint-imports
        language: system
        types: [python]
        pass_filenames: false
