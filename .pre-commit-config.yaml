# pre-commit install   — runs the same lint as .ci/run before each commit (local hook: no download)
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check
        language: system
        types: [python]
