#!/usr/bin/env bash
# The project's main job: install the package and run the quick-start example.
set -euo pipefail
cd "$(dirname "$0")/.."

python -m pip install -e .
python examples/quickstart.py
