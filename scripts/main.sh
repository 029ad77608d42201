#!/usr/bin/env bash
# The project's main job: install the package with its RL and Box2D extras and distil the shipped
# CartPole oracle into Q-BSP trees (fidelity and gameplay table; model and rules saved to
# qbsp-output/).
set -euo pipefail
cd "$(dirname "$0")/.."

# The CPU build of torch first: a plain torch requirement resolved alone may pull a CUDA build.
python -m pip install "torch==2.13.0"
python -m pip install -e ".[rl,box2d]"
# Compile the numba kernels into their on-disk cache once, so no later process waits for it.
python scripts/warm_kernels.py
qbsp distill CartPole-v1
