#!/usr/bin/env bash
# Create/refresh the project's virtual environment (.venv) with everything: the robot
# install plus the training, sweep, benchmark and test extras. Used by the README's two
# commands and by .ci/run. torch==2.13.0 goes first: it is a CPU wheel (a local wheel or
# the PyTorch CPU index), and any other torch requirement would pull a multi-GB CUDA build.
# A robot needs none of the extras: `pip install .` (see README, "Deploy").
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
python -m pip install -q --upgrade pip
python -m pip install -q torch==2.13.0
python -m pip install -q -e ".[train,sweep,bench,test]"
# the benchmarks: a distribution of their own, never in the robot wheel (`policylib bench ...`)
python -m pip install -q -e ./benchmarks
# git does not keep file modes: restore the store's read-only objects in the shipped library
find policylib/library/data/store/objects -type f -exec chmod a-w {} + 2>/dev/null || true
python -c "import torch, metaworld, zenoh, stable_baselines3; print('setup ok: torch', torch.__version__)"
