#!/usr/bin/env bash
# The project's test command: install with the test, docs and rl extras, lint, run the
# whole test suite, and build the documentation with warnings treated as errors.
set -euo pipefail
cd "$(dirname "$0")/.."

# The CPU build of torch first: a plain torch requirement resolved alone may pull a CUDA build.
python -m pip install "torch==2.13.0"
python -m pip install -e ".[test,docs,rl,box2d]"
# Compile the numba kernels into their on-disk cache once, as the main job's set-up does.
python scripts/warm_kernels.py
python -m ruff --version
python -m pytest --version
python -m sphinx --version

python -m ruff check .
python -m pytest
python -m sphinx -W --keep-going -b html docs docs/_build/html
