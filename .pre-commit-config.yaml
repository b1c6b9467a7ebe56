# Optional: `pip install pre-commit && pre-commit install` runs ruff and mypy before each commit, with the same
# tools and settings as `make test` (the project's .venv, pyproject.toml).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff
        entry: .venv/bin/ruff check
        language: system
        types: [python]
      - id: mypy
        name: mypy (daemon/)
        entry: .venv/bin/mypy
        language: system
        files: ^daemon/.*\.py$
        pass_filenames: false
