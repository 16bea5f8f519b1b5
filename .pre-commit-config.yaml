# The same gates as CI (.ci/run), with the versions installed by `pip install -e '.[lint]'`:
#   pre-commit install        once, then they run on every commit
#   pre-commit run --all-files
repos:
  - repo: local
    hooks:
      - id: ruff-check
        name: ruff check
        entry: ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format --check
        entry: ruff format --check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy (every package, as configured in pyproject.toml)
        entry: mypy
        language: system
        pass_filenames: false
        types: [python]
