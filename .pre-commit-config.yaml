# pre-commit install   — runs before each commit what .ci/run checks (local hooks on the project's .venv,
# so nothing is downloaded and the tool versions are the ones pinned in pyproject.toml's `test` extra)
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
        name: mypy (aosim/, services/)
        # the whole package every time ([tool.mypy] files): one changed file can break its importers
        entry: .venv/bin/mypy
        language: system
        types: [python]
        pass_filenames: false
