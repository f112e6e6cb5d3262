# pre-commit (https://pre-commit.com): `pip install pre-commit && pre-commit install` in the project's venv, then
# these run on every commit. Local hooks on purpose: they use the ruff, mypy and sympy of the venv (pinned by the
# `test` extra, as in .ci/run), and nothing is downloaded. `pre-commit run --all-files` runs them all once.
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: ruff check
        language: system
        types: [python]
      - id: mypy
        name: mypy (src/softseg/realtime; config in pyproject.toml)
        entry: mypy
        language: system
        pass_filenames: false
        files: ^(src/softseg/realtime/|pyproject\.toml$)
      - id: generated-code
        name: generated model code up to date (softseg fmu generate --check)
        entry: env PYTHONPATH=src python -m softseg.cli fmu generate --check
        language: system
        pass_filenames: false
        files: ^(src/softseg/plant_fmu/|pyproject\.toml$)
