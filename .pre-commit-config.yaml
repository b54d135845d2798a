# The checks of `make lint` on every commit: `pip install pre-commit && pre-commit install` in the project's .venv
# (made by `make`; its ruff and mypy are the versions constraints.txt pins). `pre-commit run --all-files` runs
# them on the whole tree.
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: ruff-format
        name: ruff format --check
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types_or: [python, pyi]
      - id: mypy
        name: mypy (wmr_gym and baselines, strict)
        entry: .venv/bin/mypy
        language: system
        types_or: [python, pyi]
        pass_filenames: false
